"""Learner updates per second: K heads batched in one step against K sequential per-head updates.

Run by hand:  python bench/bench_learner.py [--heads 8] [--batches 64 256] [--seconds 5]

Both sides use FetchReach's dimensions and the authors' network (2 shared layers + 1 per head,
256 wide). "batched" is one MultiHeadDDPG.update on [K, B, ...]; "sequential" updates K
single-head networks one after another, each on its own [1, B, ...] minibatch, which is what a
per-head loop costs. One update = every head stepped once.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bher.common.config import AgentConfig
from bher.common.types import Batch, EnvSpec, Transitions
from bher.learner.ddpg import MultiHeadDDPG

SPEC = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)


def make_batch(k: int, b: int, rng: np.random.Generator) -> Batch:
    tr = Transitions(o=rng.normal(size=(k, b, SPEC.obs_dim)).astype(np.float32),
                     g=rng.normal(size=(k, b, SPEC.goal_dim)).astype(np.float32),
                     u=rng.uniform(-1, 1, (k, b, SPEC.act_dim)).astype(np.float32),
                     r=-(rng.random((k, b)) < 0.5).astype(np.float32),
                     o2=rng.normal(size=(k, b, SPEC.obs_dim)).astype(np.float32),
                     relabeled=np.ones((k, b), bool))
    return Batch(tr, np.ones((k, b), np.float32))


def rate(step, seconds: float) -> float:
    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--batches", type=int, nargs="+", default=[64, 256])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    k = args.heads
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    print(f"{'batch':>6} {'batched upd/s':>14} {'sequential upd/s':>17} {'ratio':>7}")
    for b in args.batches:
        batched = MultiHeadDDPG(SPEC, AgentConfig(heads=k), 0.98, args.device)
        singles = [MultiHeadDDPG(SPEC, AgentConfig(heads=1), 0.98, args.device) for _ in range(k)]
        batch = make_batch(k, b, rng)
        per_head = [Batch(Transitions(*(a[i:i + 1] for a in batch.transitions)),
                          batch.weights[i:i + 1]) for i in range(k)]

        def sequential(singles=singles, per_head=per_head) -> None:
            for agent, hb in zip(singles, per_head, strict=True):
                agent.update(hb)

        r_b = rate(lambda batched=batched, batch=batch: batched.update(batch), args.seconds)
        r_s = rate(sequential, args.seconds)
        print(f"{b:>6} {r_b:>14.1f} {r_s:>17.1f} {r_b / r_s:>6.2f}x")


if __name__ == "__main__":
    main()
