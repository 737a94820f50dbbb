"""`bher experiment`: a grid of runs (environments x variants x seeds [x temperatures]).

Each run is a `bher train` subprocess with one torch thread, so `--jobs J` runs fit J cores, or
with `runner="run"` a `bher run` (the distributed service: every process one torch thread, about
one and a half cores busy per run at the goal-reaching presets). The
layout is OUT/<env>/<label>/seed<k>/, label the variant (with -T<t> in a temperature grid). A run
whose directory holds a DONE marker is kept, so an interrupted grid resumes where it stopped;
a cell without one starts again from an empty directory.

With the Slurm launcher (`run_slurm`) the cells not DONE are submitted through submitit as one
Slurm job array, one array task per cell; each task runs the same command line as a local cell
and writes the same DONE marker, so a grid resumes alike, whichever launcher ran it before.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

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


def command(run: GridRun, extra: list[str], runner: str = "train") -> list[str]:
    """The run's command line: `bher train` (one torch thread) or `bher run` (its processes take
    one torch thread each by default)."""
    cmd = [sys.executable, "-m", "bher.app.cli", runner, "--env", run.env, "--variant",
           run.variant, "--seed", str(run.seed), "--out", str(run.out), "--no-progress"]
    if runner == "train":
        cmd += ["--torch-threads", "1"]
    cmd += extra
    if run.temperature is not None:
        cmd += ["--temperature", str(run.temperature)]
    return cmd


def fresh_cell(path: Path) -> None:
    """An unfinished cell starts again from nothing: what an interrupted run left in its
    directory would otherwise come back into the new one (a `bher run`'s replay restores its
    episode log, and a fresh learner then trained on the interrupted run's episodes too)."""
    if path.exists() and not (path / DONE).exists():
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)


def run_cell(cmd: list[str], out: str, runner: str) -> int:
    """One cell, as a Slurm array task runs it: the command, its output in OUT/<runner>.log,
    and DONE on success. A cell already DONE (an array task requeued after it finished) is not
    run again. Returns the command's exit status."""
    path = Path(out)
    if (path / DONE).exists():
        return 0
    fresh_cell(path)
    t0 = time.monotonic()
    with (path / f"{runner}.log").open("w") as log:
        code = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
    if code == 0:
        (path / DONE).write_text(f"{time.monotonic() - t0:.1f} s\n")
    return code


@dataclass
class SlurmOptions:
    """Where and how big each array task of `--launcher slurm` is (sbatch's options)."""

    partition: str = ""
    """sbatch --partition; empty: the cluster's default."""
    time: int = 240
    """sbatch --time, minutes per cell: size it to the slowest cell (a goal-reaching run of
    docs/results.md takes minutes on one core, a 100-epoch robotics run hours)."""
    cpus_per_task: int = 2
    """sbatch --cpus-per-task: 1 is enough for --runner train (one torch thread), give 2 or
    more for --runner run (several processes) or --env-workers."""
    gpus_per_node: int = 0
    """sbatch --gpus-per-node, GPUs per cell (the learner uses cuda when there is one)."""
    mem_gb: int = 8
    """sbatch --mem, GB per cell (replay buffers: docs/operations.md's formula)."""
    array_parallelism: int = 64
    """sbatch --array's %N: at most this many cells run at once."""
    account: str = ""
    """sbatch --account; empty: the default."""
    qos: str = ""
    """sbatch --qos; empty: the default."""
    folder: str = ""
    """Where submitit keeps its job files and the tasks' Slurm logs; empty: OUT/slurm."""
    wait: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Wait for the array to finish and report done and failed cells (else submit and
    return; rerun the same command after the array ended to resubmit what did not finish)."""


def slurm_parameters(opts: SlurmOptions, name: str) -> dict[str, Any]:
    """The submitit parameters of one array task (AutoExecutor names: shared ones plain, the
    Slurm-only ones prefixed slurm_)."""
    params: dict[str, Any] = {"name": name, "timeout_min": opts.time,
                              "cpus_per_task": opts.cpus_per_task, "mem_gb": opts.mem_gb,
                              "slurm_array_parallelism": opts.array_parallelism}
    if opts.gpus_per_node:
        params["gpus_per_node"] = opts.gpus_per_node
    for key, value in (("slurm_partition", opts.partition), ("slurm_account", opts.account),
                       ("slurm_qos", opts.qos)):
        if value:
            params[key] = value
    return params


def check_slurm_options(opts: SlurmOptions) -> None:
    from bher.common.config.errors import ConfigError

    for name in ("time", "cpus_per_task", "mem_gb", "array_parallelism"):
        if getattr(opts, name) < 1:
            raise ConfigError(f"--slurm.{name.replace('_', '-')} must be >= 1")
    if opts.gpus_per_node < 0:
        raise ConfigError("--slurm.gpus-per-node must be >= 0")


def describe_array(runs: list[GridRun], extra: list[str], runner: str, opts: SlurmOptions,
                   folder: Path) -> str:
    """What `--dry-run` prints: the job array's parameters and each task's command line."""
    import shlex

    todo = [r for r in runs if not (r.out / DONE).exists()]
    params = slurm_parameters(opts, "bher-experiment")
    lines = [f"bher experiment: {len(runs)} cells, {len(runs) - len(todo)} already done; would "
             f"submit a Slurm job array of {len(todo)} tasks through submitit "
             f"(job files and logs in {folder}):",
             "  " + " ".join(f"{k}={v}" for k, v in params.items())]
    lines += [f"  [{i}] {r.env} {r.label} seed {r.seed}: {shlex.join(command(r, extra, runner))}"
              for i, r in enumerate(todo)]
    return "\n".join(lines)


def run_slurm(runs: list[GridRun], extra: list[str], runner: str, opts: SlurmOptions,
              folder: Path, cluster: Literal["slurm", "local"] = "slurm") -> dict[str, int]:
    """Submit the cells not DONE as one job array (submitit; cluster "local" runs the same
    submission on this machine, without sbatch: the tests). With opts.wait, wait for it and
    count done and failed cells; else count them as submitted."""
    import submitit

    todo = [r for r in runs if not (r.out / DONE).exists()]
    counts = {"kept": len(runs) - len(todo), "done": 0, "failed": 0, "submitted": 0}
    print(f"bher experiment: {len(runs)} cells, {counts['kept']} already done, {len(todo)} to "
          f"submit as a Slurm job array", flush=True)
    if not todo:
        return counts
    executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
    executor.update_parameters(**slurm_parameters(opts, "bher-experiment"))
    jobs = executor.map_array(run_cell, [command(r, extra, runner) for r in todo],
                              [str(r.out) for r in todo], [runner] * len(todo))
    counts["submitted"] = len(jobs)
    first = jobs[0].job_id.split("_")[0]
    print(f"bher experiment: submitted job array {first} ({len(jobs)} tasks); logs in {folder}",
          flush=True)
    if not opts.wait:
        return counts
    for i, (run, job) in enumerate(zip(todo, jobs, strict=True)):
        try:
            code = job.result()
        except Exception as exc:  # the task died: timeout, preemption, node failure
            code = -1
            print(f"  {run.env} {run.label} seed {run.seed}: {type(exc).__name__}: "
                  f"{str(exc).splitlines()[0] if str(exc) else ''}", flush=True)
        ok = code == 0
        counts["done" if ok else "failed"] += 1
        print(f"[{counts['kept'] + i + 1}/{len(runs)}] {run.env} {run.label} seed {run.seed}: "
              f"{'done' if ok else f'FAILED ({code}), see ' + str(run.out)}", flush=True)
    return counts


def run_grid(runs: list[GridRun], jobs: int, extra: list[str],
             runner: str = "train") -> dict[str, int]:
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
                fresh_cell(run.out)
                log = (run.out / f"{runner}.log").open("w")
                proc = subprocess.Popen(command(run, extra, runner), stdout=log,
                                        stderr=subprocess.STDOUT)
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
