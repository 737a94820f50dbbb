"""Processes on the cores they are given (`bher-* --cpus`, `bher run --learner-cpus`): the
learner's update loop on cores of its own, everything else on the others (docs/scaling.md,
the publish stall)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from bher.app.launch import Launcher
from bher.common.config.settings import build_config

TWO_CORES = pytest.mark.skipif(
    (os.cpu_count() or 1) < 2 or not hasattr(os, "sched_setaffinity"),
    reason="needs two cores and Linux's sched_setaffinity")


@TWO_CORES
def test_every_thread_goes_to_the_cores_also_those_started_before() -> None:
    code = """
import os, threading
from bher.common.cores import pin_to_cpus
seen, go = {}, threading.Event()
def early():
    go.wait()
    seen['early'] = os.sched_getaffinity(0)
t = threading.Thread(target=early)
t.start()
pin_to_cpus({1})
go.set()
t.join()
late = threading.Thread(target=lambda: seen.setdefault('late', os.sched_getaffinity(0)))
late.start()
late.join()
print(sorted(seen['early']), sorted(seen['late']), sorted(os.sched_getaffinity(0)))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60).stdout.strip()
    assert out == "[1] [1] [1]"


@pytest.mark.parametrize(("argv", "says"), [
    (["bher.replay.main", "--cpus", "4096"], "--cpus: no core 4096 on this machine"),
    (["bher.actor.main", "--cpus", "-1"], "--cpus: no core -1 on this machine"),
    (["bher.learner.main", "--publish-cpus", "0"], "--publish-cpus is for --publish-process"),
    (["bher.learner.main", "--publish-process", "--publish-cpus", "4096"],
     "--publish-cpus: no core 4096"),
])
def test_cores_this_machine_does_not_have_are_refused_before_anything_starts(
        argv: list[str], says: str) -> None:
    done = subprocess.run([sys.executable, "-m", *argv, "--env", "Point2DLargeEnv"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and says in done.stderr, done.stderr


def test_bher_run_refuses_learner_cores_that_leave_none_for_the_rest(tmp_path: Path) -> None:
    every = [str(c) for c in range(os.cpu_count() or 1)]
    done = subprocess.run([sys.executable, "-m", "bher.app.cli", "run", "--env",
                           "Point2DLargeEnv", "--out", str(tmp_path / "run"),
                           "--learner-cpus", *every], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "--learner-cpus must leave at least one" in done.stderr
    assert not (tmp_path / "run").exists()


@TWO_CORES
def test_the_learner_alone_on_its_cores_and_its_publisher_with_the_rest(tmp_path: Path) -> None:
    last = (os.cpu_count() or 2) - 1
    others = [str(c) for c in range(last)]
    cfg = build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "run")})
    children = Launcher(cfg, progress=False, learner_cpus=(last,),
                        publish_process=True)._children("tcp/127.0.0.1:1")

    def after(cmd: list[str], flag: str) -> list[str]:
        i = cmd.index(flag) + 1
        return cmd[i:i + next((j for j, a in enumerate(cmd[i:]) if a.startswith("--")),
                              len(cmd) - i)]

    cores = {c.name: after(c.cmd, "--cpus") for c in children}
    assert cores.pop("learner") == [str(last)]
    assert cores and all(v == others for v in cores.values()), cores
    learner = next(c for c in children if c.name == "learner")
    assert after(learner.cmd, "--publish-cpus") == others
    plain = Launcher(build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "b")}),
                     progress=False)._children("tcp/127.0.0.1:1")
    assert all("--cpus" not in c.cmd for c in plain)
    with pytest.raises(ValueError, match="no core 4096"):
        Launcher(cfg, progress=False, learner_cpus=(4096,))


def test_a_router_on_cores_this_machine_does_not_have_is_refused() -> None:
    done = subprocess.run([sys.executable, "-m", "bher.app.router", "--cpus", "4096",
                           "--listen", "tcp/127.0.0.1:0"], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and "--cpus: no core 4096" in done.stderr, done.stderr


@TWO_CORES
def test_the_router_routes_from_the_cores_it_is_given() -> None:
    from bher.common.bus import session as bus

    last = (os.cpu_count() or 2) - 1
    endpoint = bus.free_tcp_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "bher.app.router", "--cpus", str(last),
                             "--listen", endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and "routing on" in proc.stdout.readline()
        tids = [t.id for t in psutil.Process(proc.pid).threads()]
        assert len(tids) > 1  # Zenoh's runtime is up, and on that core too
        assert {t: os.sched_getaffinity(t) for t in tids} == {t: {last} for t in tids}
    finally:
        proc.terminate()
        proc.wait(timeout=30)
