"""Integration: the service as separate processes behind an in-process Zenoh router."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from helpers import stop_processes, wait_for

from bher.actor.replica import actor_id
from bher.app.launch import Launcher
from bher.app.trainer import SyncTrainer
from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.config.settings import build_config
from bher.common.metrics import read_metrics


def _launch(env: str, out: Path, *, sync: bool, epochs: int, until: float | None = 0.9,
            actors: int = 2, preload: bool = True, **overrides):
    cfg = build_config(env, overrides={"out": str(out), "epochs": epochs, **overrides})
    return Launcher(cfg, actors=actors, sync=sync, progress=False, until_success=until,
                    preload=preload).run()


@pytest.mark.slow
def test_distributed_point2d_reaches_0_9_and_keeps_the_paper_ratio(tmp_path, caplog) -> None:
    with caplog.at_level("WARNING", logger="bher.run"):
        out = _launch("Point2DLargeEnv", tmp_path / "run", sync=True, epochs=30)
    assert "fork server" not in caplog.text  # every child was forked by it
    assert max(out.evals.values()) >= 0.9, out.evals
    rows = read_metrics(tmp_path / "run" / "metrics.csv")
    assert rows, "the learner wrote no metrics"
    warmup = 2  # random_init 20: 2 rounds of 8 random-action episodes before the first cycle
    for r in rows:  # lock-step: exactly one cycle (8 episodes, 5 updates) per epoch
        assert r["env_steps"] == (warmup + r["epoch"]) * 8 * 50 and r["updates"] == r["epoch"] * 5
    for name in ("config.toml", "checkpoint.pt", "success_rate.png"):
        assert (tmp_path / "run" / name).exists(), name
    assert any((tmp_path / "run" / "tensorboard").iterdir())
    assert all(code is not None for code in out.returncodes.values()), "a process was left"
    # every process's CPU time was measured (the learner and the actors did real work)
    assert {"replay", "learner", "evaluator"} <= set(out.cpu_s), out.cpu_s
    # (the imports are the fork server's: the actors' own work on this numpy env is ~0.2 s)
    assert out.cpu_s["learner"] > 0.5 and sum(v for k, v in out.cpu_s.items()
                                              if k.startswith("actor-")) > 0.2, out.cpu_s
    # the server imported the children's libraries (~1.5 s CPU), not they
    assert out.cpu_s.get("forkserver", 0.0) > 0.5, out.cpu_s


@pytest.mark.slow
def test_distributed_and_synchronous_runs_are_comparable(tmp_path) -> None:
    """Same preset and seed: bher train and an asynchronous bher run see the same number of
    updates per epoch and data within the rate limiter's tolerance, and learn alike."""
    cfg = build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "train"),
                                                     "epochs": 30, "seed": 1})
    sync_rates = SyncTrainer(cfg, progress=False).run(until_success=0.9).success_rates
    # each child in its own interpreter here: the path without the fork server stays tested
    out = _launch("Point2DLargeEnv", tmp_path / "run", sync=False, epochs=30, seed=1,
                  preload=False)
    assert "forkserver" not in out.cpu_s, out.cpu_s
    dist = [out.evals[e] for e in sorted(out.evals)]
    assert max(sync_rates) >= 0.9 and max(dist) >= 0.9, (sync_rates, dist)
    # both cross 0.9 within a few epochs of each other
    first = [next(i for i, r in enumerate(rs) if r >= 0.9) for rs in (sync_rates, dist)]
    assert abs(first[0] - first[1]) <= 8, (sync_rates, dist)
    for r in read_metrics(tmp_path / "run" / "metrics.csv"):
        assert r["updates"] == r["epoch"] * 5
        cycles_in = r["env_steps"] / (8 * 50) - 2  # less the 2 warm-up rounds
        assert abs(cycles_in - r["epoch"]) <= 2.0 + 1e-9, r  # tolerance 1 cycle each way


@pytest.mark.slow
def test_distributed_fetch_reach_reaches_0_9(tmp_path) -> None:
    """... and with the paper's 10 evaluation rollouts (80 episodes per epoch, twice an
    epoch's training episodes), which the learner does not wait for: every row the learner
    closed is in metrics.csv, and each evaluation that came is joined to its own epoch's row
    whatever epoch the learner was in by then."""
    out = _launch("FetchReach", tmp_path / "run", sync=False, epochs=10)
    assert max(out.evals.values()) >= 0.9, out.evals
    rows = {int(r["epoch"]): r for r in read_metrics(tmp_path / "run" / "metrics.csv")}
    assert sorted(rows) == list(range(1, len(rows) + 1)) and len(rows) >= max(out.evals)
    for epoch, rate in out.evals.items():
        assert rows[epoch]["success_rate"] == pytest.approx(rate, abs=1e-6), (epoch, rows)
    assert all(rows[e]["updates"] == e * rows[1]["updates"] for e in rows)


def test_cpu_share_counts_a_busy_child_and_not_an_idle_one() -> None:
    from bher.app.launch import Child, CpuShare, cpu_seconds

    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        children = [Child("busy", [], busy), Child("idle", [], idle)]
        import time

        import psutil

        share, own = CpuShare(), psutil.Process(busy.pid)
        t0, cpu0 = time.monotonic(), sum(own.cpu_times()[:2])
        share.sample(children)
        time.sleep(1.5)
        share.sample(children)
        # against the kernel's own count over the same 1.5 s: on a loaded machine the busy
        # child gets less than a core, and the share must say how much it did get
        got = (sum(own.cpu_times()[:2]) - cpu0) / (time.monotonic() - t0)
        assert abs(share.share["busy"] - got) < 0.1 + 0.2 * got, (share.share, got)
        assert share.share["busy"] > 0.05 and share.share["idle"] < 0.1, share.share
        assert "busy" in share.line() and cpu_seconds(busy.pid) > 0.05
        # the busy child is restarted: its new process's seconds add to the old ones, once
        old_total = share.total["busy"]
        busy.kill()
        busy.wait()
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        children[0] = Child("busy", [], busy)
        time.sleep(1.0)
        for _ in range(3):
            share.sample(children)
        new = cpu_seconds(busy.pid)
        assert new is not None and abs(share.total["busy"] - (old_total + new)) < 0.1
    finally:
        busy.kill()
        idle.kill()
        busy.wait()
        idle.wait()
    assert cpu_seconds(busy.pid) is None  # gone: unknown, not an error


def test_cpu_seconds_count_a_process_s_descendants() -> None:
    """An evaluator's env workers are its children: their seconds are the evaluator's."""
    import os
    import signal
    import time

    from bher.app.launch import cpu_seconds

    code = "import subprocess, sys; subprocess.run([sys.executable, '-c', 'while True: pass'])"
    parent = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        time.sleep(2.0)
        # the waiting parent itself uses a few hundredths of a second; its busy child ~2 s
        assert cpu_seconds(parent.pid) > 0.5
    finally:
        os.killpg(parent.pid, signal.SIGKILL)
        parent.wait()


def _spawn(module: str, endpoint: str, log: Path, *args: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", module, "--connect", endpoint, "--no-multicast", "--run", "lj",
           "--env", "Point2DLargeEnv", "--epochs", "40", "--threads", "1", *args]
    return subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT)


@pytest.mark.slow
def test_late_actor_gets_current_weights_and_bad_messages_do_not_stop_training(
        tmp_path, router, client) -> None:
    keys = Keys("lj")
    s = client()
    procs = [
        _spawn("bher.replay.main", router, tmp_path / "replay.log", "--data-dir",
               str(tmp_path / "data")),
        _spawn("bher.learner.main", router, tmp_path / "learner.log",
               "--out", str(tmp_path / "run"), "--no-tensorboard"),
        _spawn("bher.actor.main", router, tmp_path / "a.log", "--head", "0-3"),
    ]
    late = None
    try:
        def stats() -> dict | None:
            try:
                return decode(bus.request(s, keys.stats, None, timeout=2.0))
            except (bus.NoReply, bus.RemoteError):
                return None

        wait_for(lambda: (st := stats()) and st["sampled_batches"] >= 10, 120, "training")
        # bad messages while training runs: each refused with an error reply
        for payload in (b"junk", b"\x81\xa1v\x01", b"\x93\x01\x02\x03"):
            with pytest.raises(bus.RemoteError):
                bus.request(s, keys.insert("x"), payload, timeout=5.0)
        late = _spawn("bher.actor.main", router, tmp_path / "late.log", "--head", "4-7")
        late_id = actor_id([4, 5, 6, 7])  # the default: heads and host
        st = wait_for(lambda: (x := stats()) and x["inserts_by_actor"].get(late_id, 0) >= 8
                       and x, 120, "the late actor's episodes")
        assert st["errors_total"] >= 3 and st["errors"].get("malformed", 0) >= 1
        before = st["sampled_batches"]
        wait_for(lambda: (x := stats()) and x["sampled_batches"] > before + 10, 60,
                  "training to go on")
        log = (tmp_path / "late.log").read_text()
        joined = [int(line.rsplit("version", 1)[1].split()[0]) for line in log.splitlines()
                  if "weights version" in line]
        assert joined and joined[0] >= 2, log  # the current weights, not the initial ones
    finally:
        stop_processes([*procs, *([late] if late else [])])
