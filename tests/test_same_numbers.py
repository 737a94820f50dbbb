"""Same seed, same numbers, whichever runner: `bher train` (Algorithm 2 in one process) and
`bher run --sync` (the service: replay, learner, actors and evaluator as processes on a Zenoh
router) with 1, 2 or 4 actor processes and 1, 2 or 4 minibatch requests in flight write the
same metrics.csv, every column but the timings, equal and not merely close, and the same final
weights, bit for bit."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from bher.actor.build import make_evaluator
from bher.app.launch import Launcher
from bher.app.trainer import SyncTrainer
from bher.common.config.settings import build_config, load_toml
from bher.common.envs.registry import spec_for
from bher.learner.build import make_learner
from bher.learner.checkpoint import load_checkpoint_file

TIMINGS = {"wall_s", "env_steps_per_s", "updates_per_s"}


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as fh:
        return [{k: v for k, v in row.items() if k not in TIMINGS} for row in csv.DictReader(fh)]


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    agent = load_checkpoint_file(run_dir / "checkpoint.pt")["agent"]
    return {f"{net}.{k}": v for net in ("actor", "critic", "actor_target", "critic_target")
            for k, v in agent[net].items()}


@pytest.mark.slow
@pytest.mark.parametrize("env", ["Point2DLargeEnv", "FetchReach"])
def test_bher_train_and_bher_run_sync_compute_the_same_run(env: str, tmp_path: Path) -> None:
    overrides = {"epochs": 3, "seed": 3, "torch_threads": 1}
    cfg = build_config(env, overrides={**overrides, "out": str(tmp_path / "train")})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
    want = _rows(tmp_path / "train")
    assert len(want) == 3 and all(float(r["critic_loss"]) > 0 for r in want), want
    weights = _weights(tmp_path / "train")
    for actors, prefetch in ((1, 1), (2, 2), (4, 4)):
        out = tmp_path / f"run-{actors}"
        cfg = build_config(env, overrides={**overrides, "out": str(out)})
        outcome = Launcher(cfg, actors=actors, sync=True, progress=False,
                           prefetch=prefetch).run()
        assert not outcome.interrupted
        got = _rows(out)
        for epoch, (a, b) in enumerate(zip(want, got, strict=True), 1):
            differ = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
            assert not differ, f"{actors} actor processes, epoch {epoch}: {differ}"
        run_weights = _weights(out)
        assert run_weights.keys() == weights.keys()
        for name, w in weights.items():
            assert torch.equal(w, run_weights[name]), f"{actors} actors: {name} differs"
        record = load_toml(out / "config.toml")
        assert record.seed == 3 and record.env == cfg.env


def test_an_unchanged_checkpoint_evaluates_the_same(tmp_path: Path) -> None:
    """Two evaluators built from one run's record and checkpoint: the same episodes."""
    cfg = build_config("Point2DLargeEnv", overrides={"epochs": 1, "out": str(tmp_path / "r"),
                                                     "torch_threads": 1})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
    state = load_checkpoint_file(tmp_path / "r" / "checkpoint.pt")
    cfg = load_toml(tmp_path / "r" / "config.toml")
    spec = spec_for(cfg.env)
    agent = make_learner(cfg, spec).agent
    agent.load_state_dict(state["agent"])
    results = []
    for _ in range(2):
        evaluator = make_evaluator(cfg, spec)
        try:
            evaluator.policy.load_weights(agent.actor_state(), agent.norm_state(),
                                          int(state["version"]))
            episodes = evaluator.generate(explore=False)
            results.append((episodes, evaluator.evaluate(2)))
        finally:
            evaluator.close()
    (a, rate_a), (b, rate_b) = results
    for field in ("o", "ag", "g", "u", "success"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert rate_a == rate_b


@pytest.mark.slow
def test_a_lock_step_replay_killed_mid_run_restarts_into_the_same_numbers(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`bher run --sync` whose replay dies (os._exit, as SIGKILL) in the middle of the run and is
    started again by bher run on its data directory: the restore replays the log, redraws the
    minibatches served before the crash (so the minibatch stream goes on where it was), and
    holds B_h back until the learner's critic of the refill's version is in and B_h is
    rescored with it. The run then computes `bher train`'s numbers, bit for bit."""
    from bher.replay import faults

    overrides = {"epochs": 3, "seed": 3, "torch_threads": 1, "n_cycles": 2}
    env = "Point2DLargeEnv"
    cfg = build_config(env, overrides={**overrides, "out": str(tmp_path / "train")})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
    want, weights = _rows(tmp_path / "train"), _weights(tmp_path / "train")
    fired = tmp_path / "fired"
    # the log's records come in a fixed order: 4 warm-up inserts (2 rounds, 2 actors), then per
    # cycle 2 inserts and 5 minibatches; the 23rd is cycle 3's third minibatch, written and
    # not yet synced (nor answered) when the replay dies
    monkeypatch.setenv(faults.ENV, f"log_write:23:{fired}")
    out = tmp_path / "run"
    cfg = build_config(env, overrides={**overrides, "out": str(out)})
    outcome = Launcher(cfg, actors=2, sync=True, progress=False).run()
    assert not outcome.interrupted and fired.exists(), "the replay was not killed"
    log = (out / "logs" / "replay.log").read_text()
    assert "restored 0 episodes from the checkpoint" in log and "Traceback" not in log
    assert "B_h waits for the critic of version 2" in log  # rescored before it is sampled
    got = _rows(out)
    for epoch, (a, b) in enumerate(zip(want, got, strict=True), 1):
        differ = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        assert not differ, f"epoch {epoch}: {differ}"
    for name, w in weights.items():
        assert torch.equal(w, _weights(out)[name]), f"{name} differs"


@pytest.mark.slow
def test_the_weights_from_a_process_of_their_own_compute_the_same_run(tmp_path: Path) -> None:
    """`--publish-process`: the learner hands each version to a child through shared memory;
    under --sync the run is the one `bher train` computes, row for row and bit for bit. Where
    there are two cores, also with the learner on one of its own (`--learner-cpus`) and the
    rest, its publisher included, on the others."""
    overrides = {"epochs": 2, "seed": 5, "torch_threads": 1}
    env = "Point2DLargeEnv"
    cfg = build_config(env, overrides={**overrides, "out": str(tmp_path / "train")})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
    want = _rows(tmp_path / "train")
    out = tmp_path / "run"
    cfg = build_config(env, overrides={**overrides, "out": str(out)})
    last = (os.cpu_count() or 1) - 1
    cores = (last,) if last >= 1 and hasattr(os, "sched_setaffinity") else ()
    mine = os.sched_getaffinity(0) if cores else set()
    outcome = Launcher(cfg, actors=2, sync=True, progress=False, publish_process=True,
                       learner_cpus=cores).run()
    assert not outcome.interrupted
    if cores:  # the launcher pinned itself for the run only
        assert os.sched_getaffinity(0) == mine
        assert f"on cores {last} only" in (out / "logs" / "learner.log").read_text()
        assert "on cores 0" in (out / "logs" / "replay.log").read_text()
    assert _rows(out) == want
    weights, run_weights = _weights(tmp_path / "train"), _weights(out)
    assert all(torch.equal(w, run_weights[k]) for k, w in weights.items())
    assert "weights published from a process of their own" in (
        out / "logs" / "learner.log").read_text()
