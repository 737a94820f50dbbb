"""bher run's children below the evaluator's CPU priority: nothing waits for the evaluation,
so on shared cores it must go first (docs/operations.md)."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from bher.app.launch import Launcher
from bher.common.config.settings import build_config


def test_lower_priority_lowers_the_process_and_its_autogroup() -> None:
    code = ("import os, pathlib; from bher.common.process import lower_priority; "
            "lower_priority(7); print(os.getpriority(os.PRIO_PROCESS, 0)); "
            "p = pathlib.Path('/proc/self/autogroup'); "
            "print(p.read_text().split('nice')[-1].strip() if p.exists() else 'none')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, start_new_session=True).stdout.split()
    base = subprocess.run([sys.executable, "-c", "import os; print(os.getpriority("
                           "os.PRIO_PROCESS, 0))"], capture_output=True, text=True,
                          check=True).stdout.strip()
    assert int(out[0]) == min(19, int(base) + 7)
    if out[1] != "none":  # the kernel groups sessions: the group's nice is the one that ranks
        assert int(out[1]) == 7


def test_the_evaluator_alone_keeps_the_launcher_s_priority(tmp_path: Path) -> None:
    cfg = build_config("Point2DLargeEnv", overrides={"out": str(tmp_path / "run")})
    children = Launcher(cfg, progress=False)._children("tcp/127.0.0.1:1")
    nice = {c.name: c.cmd[c.cmd.index("--nice") + 1] if "--nice" in c.cmd else None
            for c in children}
    assert nice.pop("evaluator") is None
    assert set(nice.values()) == {"10"} and {"replay", "learner"} <= set(nice), nice
    same = Launcher(replace(cfg, out=str(tmp_path / "same")),
                    progress=False, training_nice=0)._children("tcp/127.0.0.1:1")
    assert all("--nice" not in c.cmd for c in same)
    with pytest.raises(ValueError, match="training_nice"):
        Launcher(cfg, progress=False, training_nice=20)


def test_a_bad_nice_is_refused_before_anything_starts() -> None:
    done = subprocess.run([sys.executable, "-m", "bher.replay.main", "--nice", "25"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--nice must be in [0, 19]" in done.stderr
