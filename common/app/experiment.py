"""`bher experiment`: a grid of runs (environments x variants x seeds [x temperatures]).

Each run is a `bher train` subprocess with one torch thread, so `--jobs J` runs fit J cores. The
layout is OUT/<env>/<label>/seed<k>/, label the variant (with -T<t> in a temperature grid). A run
whose directory holds a DONE marker is kept, so an interrupted grid resumes where it stopped.
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

DONE = "DONE"


@dataclass(frozen=True)
class GridRun:
    env: str
    variant: str
    seed: int
    temperature: float | None
    out: Path

    @property
    def label(self) -> str:
        return self.variant if self.temperature is None else f"{self.variant}-T{self.temperature:g}"


def grid(envs: list[str], variants: list[str], seeds: int, out: Path,
         temperatures: list[float] | None = None, first_seed: int = 0) -> list[GridRun]:
    runs = []
    for env in envs:
        for variant in variants:
            for t in temperatures or [None]:
                for seed in range(first_seed, first_seed + seeds):
                    label = variant if t is None else f"{variant}-T{t:g}"
                    runs.append(GridRun(env, variant, seed, t, out / env / label / f"seed{seed}"))
    return runs


def command(run: GridRun, extra: list[str]) -> list[str]:
    cmd = [sys.executable, "-m", "bher.common.app.cli", "train", "--env", run.env, "--variant",
           run.variant, "--seed", str(run.seed), "--out", str(run.out), "--torch-threads", "1",
           "--no-progress", *extra]
    if run.temperature is not None:
        cmd += ["--temperature", str(run.temperature)]
    return cmd


def run_grid(runs: list[GridRun], jobs: int, extra: list[str]) -> dict[str, int]:
    """Run what is not DONE, `jobs` at a time; returns counts of kept, done and failed runs."""
    todo = [r for r in runs if not (r.out / DONE).exists()]
    counts = {"kept": len(runs) - len(todo), "done": 0, "failed": 0}
    print(f"bher experiment: {len(runs)} runs, {counts['kept']} already done, {len(todo)} to go, "
          f"{jobs} at a time", flush=True)
    active: list[tuple[GridRun, subprocess.Popen, float]] = []
    try:
        while todo or active:
            while todo and len(active) < jobs:
                run = todo.pop(0)
                run.out.mkdir(parents=True, exist_ok=True)
                log = (run.out / "train.log").open("w")
                proc = subprocess.Popen(command(run, extra), stdout=log, stderr=subprocess.STDOUT)
                log.close()
                active.append((run, proc, time.monotonic()))
            time.sleep(0.5)
            for item in list(active):
                run, proc, t0 = item
                if proc.poll() is None:
                    continue
                active.remove(item)
                ok = proc.returncode == 0
                counts["done" if ok else "failed"] += 1
                if ok:
                    (run.out / DONE).write_text(f"{time.monotonic() - t0:.1f} s\n")
                n = counts["done"] + counts["failed"] + counts["kept"]
                print(f"[{n}/{len(runs)}] {run.env} {run.label} seed {run.seed}: "
                      f"{'done' if ok else f'FAILED ({proc.returncode}), see ' + str(run.out)} "
                      f"in {time.monotonic() - t0:.0f} s", flush=True)
    finally:
        for _, proc, _ in active:  # Ctrl-C: unfinished runs stay not DONE and rerun next time
            proc.terminate()
            proc.wait()
    return counts
