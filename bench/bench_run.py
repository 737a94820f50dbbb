"""`bher run` against `bher train`: wall time to evaluation success >= 0.9, same preset and seeds.

Run by hand:  python bench/bench_run.py [--env FetchReach] [--seeds 3] [--epochs 15]
                                        [--actors 2] [--precision float32] [--no-preload]
                                        [--cycles N] [--test-rollouts N]

Each seed runs `bher train` (the one-process runner, torch's default threads) and then `bher run`
(router, replay, learner, 2 actors, evaluator as processes, 1 torch thread each), one at a
time, both stopping at the first epoch whose evaluation reaches 0.9. Each runs in a fresh
Python process, and its time is counted from that process's start (interpreter, imports and
environment construction included) to the moment it prints the evaluation that reaches 0.9:
what a user waits. "s to the end" adds the stop (checkpoints, bher run's plot).
`--no-preload` starts each of bher run's processes in its own interpreter instead of forking
them from bher run's fork server. The table gives per-seed figures, medians and the
ratio run/train (issue target: <= 1.2) and, for bher run, the CPU seconds of each process.
`--cycles` and `--test-rollouts` shrink the preset's epoch (n_cycles, n_test_rollouts) for a
smoke test; the figures above are the preset's.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bher.common.config.settings import build_config


def child(how: str, cfg_json: str) -> None:
    """One timed run in this (fresh) process; prints a JSON line with its result."""
    spec = json.loads(cfg_json)
    cfg = build_config(spec["env"], overrides=spec["overrides"])
    cpu: dict[str, float] = {}
    if how == "train":
        from bher.app.trainer import SyncTrainer

        rates = SyncTrainer(cfg, progress=False, verbose=True,
                            tensorboard=False).run(until_success=0.9).success_rates
    else:
        from bher.app.launch import Launcher

        out = Launcher(cfg, actors=spec["actors"], sync=spec["sync"], progress=False,
                       until_success=0.9, preload=spec["preload"]).run()
        rates, cpu = [out.evals[e] for e in sorted(out.evals)], out.cpu_s
    print(json.dumps({"rates": rates, "cpu": cpu, "end": time.time()}), flush=True)


def timed(how: str, spec: dict) -> tuple[int | None, float | None, float, dict[str, float]]:
    """Runs one child; returns the first epoch whose success is >= 0.9 (None if none), the
    seconds from its start to the line that printed it (None if none) and to its runner's
    return, and its CPU."""
    start = time.time()
    errors = tempfile.TemporaryFile("w+")  # a file, not a pipe: a chatty child cannot block
    proc = subprocess.Popen([sys.executable, __file__, "--child", how, json.dumps(spec)],
                            stdout=subprocess.PIPE, stderr=errors, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    printed: dict[int, float] = {}  # epoch: when its "epoch N: success" line arrived
    result = None
    assert proc.stdout is not None
    for line in proc.stdout:
        if m := re.match(r"epoch (\d+): success", line):
            printed.setdefault(int(m.group(1)), time.time() - start)
        elif line.startswith("{"):
            result = json.loads(line)
    errors.seek(0)
    err = errors.read()
    errors.close()
    if proc.wait() != 0 or result is None:
        raise SystemExit(f"bher {how} failed ({proc.returncode}):\n{err[-3000:]}")
    reached = next((i + 1 for i, r in enumerate(result["rates"]) if r >= 0.9), None)
    return reached, printed.get(reached) if reached else None, result["end"] - start, \
        result["cpu"]


def main() -> None:
    if len(sys.argv) == 4 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3])
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="FetchReach")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--epochs", type=int, default=15, help="at most this many epochs per run")
    p.add_argument("--actors", type=int, default=2)
    p.add_argument("--precision", default="float32", choices=("float32", "bfloat16"))
    p.add_argument("--sync", action="store_true", help="bher run --sync (lock-step)")
    p.add_argument("--no-preload", action="store_true",
                   help="bher run's processes each in their own interpreter (no fork server)")
    p.add_argument("--cycles", type=int, default=None,
                   help="cycles per epoch (n_cycles; default: the preset's)")
    p.add_argument("--test-rollouts", type=int, default=None,
                   help="evaluation rollouts per epoch (n_test_rollouts; default: the preset's)")
    args = p.parse_args()
    shrink = {k: v for k, v in (("n_cycles", args.cycles),
                                ("n_test_rollouts", args.test_rollouts)) if v is not None}
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_run-") as tmp:
        for seed in range(args.seeds):
            for how in ("train", "run"):
                spec = {"env": args.env, "actors": args.actors, "sync": args.sync,
                        "preload": not args.no_preload, "overrides": {
                            "epochs": args.epochs, "seed": seed,
                            "out": str(Path(tmp) / f"{how}-{seed}"),
                            "agent": {"precision": args.precision}, **shrink}}
                reached, wall, total, cpu = timed(how, spec)
                rows.append((how, seed, reached, wall, total, cpu))
                print(f"{how} seed {seed}: epoch {reached}, {wall or 0:.1f} s to 0.9, "
                      f"{total:.1f} s to the end", flush=True)
    print(f"\n# bher run vs bher train: {args.env}, time to success >= 0.9 "
          f"(precision {args.precision}, {args.actors} actor processes"
          f"{', bher run --sync' if args.sync else ''}"
          f"{', no fork server' if args.no_preload else ''})\n")
    print("| runner | seed | epoch reached | s to 0.9 | s to the end | CPU s by process |")
    print("|---|---|---|---|---|---|")
    for how, seed, reached, wall, total, cpu in rows:
        procs = ", ".join(f"{k} {v:.1f}" for k, v in cpu.items()) or "one process"
        shown = f"{wall:.1f}" if wall is not None else "-"
        print(f"| bher {how} | {seed} | {reached or 'never'} | {shown} | {total:.1f} | {procs} |")
    med = {how: statistics.median(w for h, _, r, w, _, _ in rows if h == how and r)
           for how in ("train", "run") if any(h == how and r for h, _, r, _, _, _ in rows)}
    print()
    for how, m in med.items():
        print(f"- median wall s to 0.9, bher {how}: {m:.1f}")
    if len(med) == 2:
        ratio = med["run"] / med["train"]
        verdict = "met" if ratio <= 1.2 else "NOT met"
        print(f"- ratio run/train: {ratio:.2f} (target <= 1.2: {verdict})")


if __name__ == "__main__":
    main()
