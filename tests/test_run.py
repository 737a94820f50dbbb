"""One way to resolve a run (`resolve_run`), used by every entry point: the caller's
configuration is never changed, and builders set nothing process-wide."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from bher.app.launch import Launcher
from bher.common.config.errors import ConfigError
from bher.common.config.run import resolve_run
from bher.common.config.settings import build_config
from bher.common.envs.base import UnknownEnvironmentError
from bher.common.envs.registry import spec_for
from bher.common.metrics import epoch_line
from bher.learner.build import make_learner


def test_a_run_fills_the_derived_values_in_a_copy() -> None:
    cfg = build_config("Point2DLargeEnv", overrides={"agent": {"heads": 2}})
    before = copy.deepcopy(cfg)
    run = resolve_run(cfg)
    assert cfg == before  # the caller's, untouched
    assert run.cfg is not cfg and run.cfg.agent is not cfg.agent
    assert run.cfg.agent.gamma == pytest.approx(0.98)  # 1 - 1/T, T = 50
    assert run.cfg.replay.her_buffer_size == 64 * 5 * 2 == run.cfg.replay.refill
    assert run.spec == spec_for("Point2DLargeEnv")
    assert run.run_dir == Path("runs/Point2DLargeEnv-bher-s0") and run.threads == 0
    assert run.device == torch.device("cpu") or torch.cuda.is_available()


def test_the_run_directory_and_threads_each_entry_point_defaults_to(tmp_path: Path) -> None:
    cfg = build_config("Point2DLargeEnv")
    bus = resolve_run(cfg, default_dir=tmp_path / "by-name", default_threads=1)
    assert bus.run_dir == tmp_path / "by-name" and bus.threads == 1  # a bus process's
    cfg.out, cfg.torch_threads = str(tmp_path / "given"), 3
    given = resolve_run(cfg, default_dir=tmp_path / "by-name", default_threads=1)
    assert given.run_dir == tmp_path / "given" and given.threads == 3  # flags win


def test_an_unknown_env_fails_at_once_and_a_missing_gpu_where_it_is_used() -> None:
    with pytest.raises(UnknownEnvironmentError):
        resolve_run(build_config("NoSuchEnv-v0"))
    if not torch.cuda.is_available():
        # an actor of it starts (it acts on the CPU); what computes on the device does not
        run = resolve_run(build_config("Point2DLargeEnv", overrides={"agent": {"device": "cuda"}}))
        with pytest.raises(ConfigError, match="cuda"):
            _ = run.device


def test_the_launcher_leaves_the_callers_configuration_as_it_was(tmp_path: Path) -> None:
    cfg = build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "run")})
    before = copy.deepcopy(cfg)
    launcher = Launcher(cfg, progress=False)  # writes config.toml; starts nothing yet
    assert cfg == before and launcher.cfg is not cfg
    assert launcher.cfg.out == str(tmp_path / "run") and launcher.cfg.agent.gamma > 0


def test_building_the_learner_leaves_torchs_generator_alone() -> None:
    cfg = resolve_run(build_config("Point2DLargeEnv", overrides={"agent": {"hidden": 16}})).cfg
    spec = spec_for(cfg.env)
    torch.manual_seed(123)
    want = torch.rand(4)
    torch.manual_seed(123)
    a = make_learner(cfg, spec).agent
    assert torch.equal(torch.rand(4), want)  # the caller's stream goes on where it was
    b = make_learner(cfg, spec).agent  # and the weights come from the run's seed alone
    for x, y in zip(a.actor.parameters(), b.actor.parameters(), strict=True):
        assert torch.equal(x, y)


def test_one_epoch_line_whatever_the_row_holds() -> None:
    row = {"epoch": 3, "success_rate": 0.5, "env_steps": 1200, "updates": 25,
           "env_steps_per_s": 300.4, "updates_per_s": 4.02}
    assert epoch_line(row) == ("epoch 3: success 0.500  env steps 1200  updates 25  300 steps/s"
                               "  4.0 updates/s")
    # bher run's: the evaluator's result with what the launcher measures live
    assert epoch_line({"epoch": 3, "success_rate": 0.5}, "cpu replay 35%", "") == (
        "epoch 3: success 0.500  cpu replay 35%")
