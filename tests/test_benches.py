"""Every script in bench/ runs with its smallest arguments (issue 40): a smoke test, so that a
bench cannot rot unnoticed. Each runs as its own process, as by hand, from the repository
root; it must exit 0 and print its table. No figure is asserted: these runs are too short to
measure anything."""

from __future__ import annotations

import importlib.util
import os
import string
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"


@dataclass(frozen=True)
class Smoke:
    args: tuple[str, ...]  # "{name}": the fixture `name`'s value ("{tmp}": the test's tmp_path)
    prints: str  # part of a line of its table (a header)
    netns: bool = False  # needs network namespaces (root, iproute2): skipped where none


SMOKES: dict[str, Smoke] = {
    "bench_bus.py": Smoke(("--inserts", "1", "--samples", "2", "--updates", "1",
                           "--settings", "on-fsync", "--actor-epochs", "0"), "insert tr/s"),
    "bench_epoch.py": Smoke(("--env", "Point2DLargeEnv", "--cycles", "1", "--threads", "1",
                             "--precision", "float32", "--env-workers", "1"),
                            "| precision | torch threads | env workers |"),
    "bench_handreach_goals.py": Smoke(("{handreach_checkpoint}", "--episodes", "1",
                                       "--reach-goals", "1", "--starts", "1"),
                                      "| goal asks | goals | within 0.01 |"),
    "bench_hardening.py": Smoke(("--rounds", "1", "--no-run"),
                                "| kill -9 rounds of the replay (3 writers) |"),
    "bench_hosts.py": Smoke(("--remote-hosts", "1", "--subscribers", "1", "--publications", "2",
                             "--gap", "0.05", "--heads", "2", "--layouts", "per-host"),
                            "| layout | received |", netns=True),
    "bench_learner.py": Smoke(("--heads", "2", "--batches", "8", "--seconds", "0.05",
                               "--threads", "1", "--precision", "float32"),
                              "| batch | precision |"),
    "bench_peer.py": Smoke(("--methods", "bher", "--seeds", "1", "--budget", "400",
                            "--eval-rollouts", "1", "--bher-set", "random_init=0"),
                           "| method | seeds reached | median env steps |"),
    "bench_precision.py": Smoke(("{point2d_checkpoint}", "--rounds", "1", "--transitions", "64",
                                 "--batches", "1"), "| gradient cosine against float32"),
    "bench_refill.py": Smoke(("--env", "Point2DLargeEnv", "--workers", "1", "--repeats", "1"),
                             "| scorer threads W |"),
    "bench_replay_memory.py": Smoke((), "RSS above the empty replay"),
    "bench_rollout.py": Smoke(("--env", "Point2DLargeEnv", "--heads", "2", "--episodes", "1",
                               "--repeats", "1"), "act/1-draw"),
    "bench_run.py": Smoke(("--env", "Point2DLargeEnv", "--seeds", "1", "--epochs", "1",
                           "--actors", "1", "--cycles", "1", "--test-rollouts", "1"),
                          "| runner | seed | epoch reached |"),
    "bench_scale.py": Smoke(("--actors", "1", "--seconds", "1", "--procs", "1"),
                            "| N | learner busy |"),
    "bench_score.py": Smoke(("--rows", "256", "--threads", "1", "--repeats", "1", "--chunks",
                             "256", "--precision", "float32"), "| precision | torch threads |"),
    "plot_scale.py": Smoke(("quick={scale_table}", "--out", "{tmp}/scaling.png"), "wrote "),
}
NOT_BENCHES = {"timing.py": "a helper the benches import"}


def test_every_bench_has_a_smoke_test() -> None:
    scripts = {p.name for p in BENCH.glob("*.py")}
    assert scripts - set(NOT_BENCHES) == set(SMOKES), "add the new bench to SMOKES"


_CHECKPOINTS = """
import sys
from bher.app.trainer import SyncTrainer
from bher.common.config.settings import build_config

for env, extra in (("Point2DLargeEnv", {}), ("HandReach", {"batch_size": 16})):
    cfg = build_config(env, overrides={
        "out": f"{sys.argv[1]}/{env}", "epochs": 1, "n_cycles": 1, "n_batches": 1,
        "n_test_rollouts": 1, "random_init": 0, "env_workers": 1, "torch_threads": 1,
        "agent": {"heads": 2, "hidden": 16}, **extra})
    SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False).run()
"""


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`bher train` checkpoints of the smallest runs (one epoch of one cycle), made in a process
    of their own: a trainer sets torch's threads and seeds in the process that runs it."""
    out = tmp_path_factory.mktemp("checkpoints")
    subprocess.run([sys.executable, "-c", _CHECKPOINTS, str(out)], check=True, timeout=300)
    return out


@pytest.fixture
def point2d_checkpoint(checkpoints: Path) -> str:
    return str(checkpoints / "Point2DLargeEnv" / "checkpoint.pt")


@pytest.fixture
def handreach_checkpoint(checkpoints: Path) -> str:
    return str(checkpoints / "HandReach" / "checkpoint.pt")


@pytest.fixture
def scale_table(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A table as bench_scale prints it (its own formatter), for plot_scale to read back."""
    spec = importlib.util.spec_from_file_location("bench_scale", BENCH / "bench_scale.py")
    assert spec is not None and spec.loader is not None
    scale = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_scale", scale)  # its dataclasses look it up
    spec.loader.exec_module(scale)
    rows = [{key: n if fmt == "d" else float(n) for _, key, fmt in scale.COLUMNS}
            for n in (1, 16)]
    path = tmp_path / "scale.txt"
    path.write_text("preamble\n\n" + scale.table(rows) + "\n")
    return str(path)


@pytest.mark.parametrize("script", sorted(SMOKES))
def test_bench_runs(script: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    smoke = SMOKES[script]
    if smoke.netns:
        from netns import why_no_namespaces

        if why := why_no_namespaces(f"bs{os.getpid() % 100000}"):
            pytest.skip(why)
    names = {f for a in smoke.args for _, f, _, _ in string.Formatter().parse(a) if f}
    values = {n: str(tmp_path) if n == "tmp" else request.getfixturevalue(n) for n in names}
    cmd = [sys.executable, str(BENCH / script), *(a.format(**values) for a in smoke.args)]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    tail = f"\n--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-3000:]}"
    assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}{tail}"
    assert smoke.prints in proc.stdout, f"{script} printed no {smoke.prints!r}{tail}"
