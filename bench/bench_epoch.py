"""Seconds per epoch of `bher train`, phase by phase, from a short run of the real trainer.

Run by hand:  python bench/bench_epoch.py [--env HandReach] [--cycles 10] [--threads 0 1]
                                          [--precision float32 bfloat16] [--env-workers 1 2]

For each (precision, torch threads) it runs `--cycles` cycles of the environment's preset in
`SyncTrainer` and times each phase where the trainer calls it: rollouts (every head's
exploratory episodes), the refill of B_h (relabel and score with the critic, Algorithm 1),
the minibatch sampling, the updates, the target networks and the evaluation. Per-cycle
phases are scaled to the preset's cycles per epoch and the evaluation to its
n_test_rollouts, so the last column is a whole epoch's estimate. Threads 0 is torch's
default (both cores here, as `bher train` uses when it is the only busy process). Env workers
is bher train's env_workers (1: every simulator steps in the trainer's process; n: the
trainer's process and n - 1 worker processes; 0, the default: 2 here).

The last columns give an approximate floor for the epoch: the matmul FLOPs of its updates
and refills (counted from the layer sizes, as bench_learner counts an update's), and the
seconds they take at the rate of a plain [4096, 256] x [256, 256] matmul in the row's
precision on the row's threads, timed right after the row ("floor"). Rollouts and
evaluation come on top. Like the bher command, the bench sets GOMP_SPINCOUNT to 10 000
unless GOMP_SPINCOUNT or OMP_WAIT_POLICY is set (app/openmp.py).
"""

from __future__ import annotations

import argparse
import collections
import tempfile

from bher.app.openmp import default_openmp_spin

default_openmp_spin()  # as the bher command sets it, before torch loads

import torch  # noqa: E402
from bench_learner import matmul_peak, score_flops, update_flops  # noqa: E402
from timing import time_calls  # noqa: E402

from bher.app.trainer import SyncTrainer  # noqa: E402
from bher.common.config.settings import TrainConfig, build_config  # noqa: E402
from bher.common.types import EnvSpec  # noqa: E402

PHASES = ("rollouts", "refill B_h", "sample", "updates", "targets")
DEFAULT_THREADS = torch.get_num_threads()  # the trainer leaves threads 0 to torch


def measure(env: str, cycles: int, threads: int, precision: str,
            env_workers: int = 0) -> dict[str, float]:
    torch.set_num_threads(threads or DEFAULT_THREADS)  # undo an earlier setting's
    with tempfile.TemporaryDirectory(prefix="bench_epoch-") as tmp:
        cfg = build_config(env, overrides={
            "epochs": 1, "n_cycles": cycles, "n_test_rollouts": 2, "random_init": 0,
            "out": tmp, "torch_threads": threads, "env_workers": env_workers,
            "agent": {"precision": precision}})
        preset = build_config(env)
        trainer = SyncTrainer(cfg, progress=False, verbose=False, tensorboard=False)
        totals: collections.Counter = collections.Counter()
        for obj, name, key in ((trainer.explorer, "generate", "rollouts"),
                               (trainer.replay.core, "refill_if_due", "refill B_h"),
                               (trainer.replay.core, "sample", "sample"),
                               (trainer.agent, "update", "updates"),
                               (trainer.agent, "update_targets", "targets"),
                               (trainer.evaluator, "evaluate", "evaluation")):
            time_calls(obj, name, key, totals)
        trainer.run()
        per_epoch = {k: totals[k] * preset.n_cycles / cycles for k in PHASES}
        per_epoch["evaluation"] = totals["evaluation"] * preset.n_test_rollouts / 2
        per_epoch["threads"] = torch.get_num_threads()
        per_epoch["tflop"] = epoch_flops(preset, trainer.spec) / 1e12
        return per_epoch


def epoch_flops(cfg: TrainConfig, spec: EnvSpec) -> float:
    """Matmul FLOPs of one epoch's updates and B_h refills (the scoring of Algorithm 1)."""
    k, hidden = cfg.agent.heads, cfg.agent.hidden
    shared = cfg.agent.shared_layers
    updates = cfg.n_cycles * cfg.n_batches * update_flops(k, cfg.batch_size, hidden, spec, shared)
    return updates + cfg.n_cycles * score_flops(k, cfg.refill(), hidden, spec, shared)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="HandReach")
    p.add_argument("--cycles", type=int, default=10, help="cycles measured per setting")
    p.add_argument("--threads", type=int, nargs="+", default=[0, 1])
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--env-workers", type=int, nargs="+", default=[0])
    args = p.parse_args()
    preset = build_config(args.env)
    print(f"# {args.env} preset: seconds per epoch ({preset.n_cycles} cycles x "
          f"{preset.n_batches} updates of {preset.agent.heads} x {preset.batch_size}, "
          f"{preset.n_test_rollouts} evaluation rollouts), from {args.cycles} cycles\n")
    cols = (*PHASES, "evaluation")
    print("| precision | torch threads | env workers | " + " | ".join(cols)
          + " | epoch | matmul TFLOP | GFLOP/s peak | floor |")
    print("|---|---|---|" + "---|" * (len(cols) + 4))
    for precision in args.precision:
        for threads in args.threads:
            for workers in args.env_workers:
                r = measure(args.env, args.cycles, threads, precision, workers)
                total = sum(r[c] for c in cols)
                peak = matmul_peak(2.0, getattr(torch, precision))  # threads as measure() left
                print(f"| {precision} | {int(r['threads'])} | {workers} | "
                      + " | ".join(f"{r[c]:.1f}" for c in cols) + f" | {total:.1f} "
                      f"| {r['tflop']:.2f} | {peak:.0f} | {1e3 * r['tflop'] / peak:.1f} |",
                      flush=True)


if __name__ == "__main__":
    main()
