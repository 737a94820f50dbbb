"""Learner updates per second of the three optimizer steps, and the batched form's FLOP rate.

Run by hand:  python bench/bench_learner.py [--heads 8] [--batches 64 256] [--seconds 5]
                                            [--threads N] [--device cpu|cuda]
                                            [--precision float32 bfloat16]

FetchReach's dimensions and the authors' network (2 shared layers + 1 per head, 256 wide).
One update = every head's critic and actor stepped once on its own minibatch ([K, B, ...]):
- sequential: the authors' loop, head by head (the reference semantics);
- batched: the same K per-head Adam optimizers, gradients from one batched pass;
- summed: the K losses summed into one Adam step (the trunk takes one step).
The FLOPs of one update are its matmuls, counted from the layer sizes (`update_flops`: the
target pass, the critic's forward and backward, the actor's forward, the critic's forward
and its input-gradient pass, the actor's backward); "matmul peak" is a plain
[4096, 256] x [256, 256] float32 matmul timed in the same process, a ceiling for layers this
wide.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from bher.common.config.settings import AgentConfig
from bher.common.types import Batch, EnvSpec, Transitions
from bher.learner.ddpg import MultiHeadDDPG

SPEC = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)
MODES = ("sequential", "batched", "summed")


def make_batch(k: int, b: int, rng: np.random.Generator) -> Batch:
    tr = Transitions(o=rng.normal(size=(k, b, SPEC.obs_dim)).astype(np.float32),
                     g=rng.normal(size=(k, b, SPEC.goal_dim)).astype(np.float32),
                     u=rng.uniform(-1, 1, (k, b, SPEC.act_dim)).astype(np.float32),
                     r=-(rng.random((k, b)) < 0.5).astype(np.float32),
                     o2=rng.normal(size=(k, b, SPEC.obs_dim)).astype(np.float32),
                     relabeled=np.ones((k, b), bool))
    return Batch(tr, np.ones((k, b), np.float32))


def update_flops(k: int, b: int, hidden: int = 256, spec: EnvSpec = SPEC) -> float:
    """Matmul FLOPs of one update of every head (2 per multiply-add)."""
    def forward(n_in: int, n_out: int) -> float:  # trunk 2 layers, head 1 layer + output
        sizes = [(n_in, hidden), (hidden, hidden), (hidden, hidden), (hidden, n_out)]
        return 2.0 * k * b * sum(i * o for i, o in sizes)

    f_actor = forward(spec.obs_dim + spec.goal_dim, spec.act_dim)
    f_critic = forward(spec.obs_dim + spec.goal_dim + spec.act_dim, 1)
    # targets F_a + F_c; critic 3 F_c; actor F_a + F_c, then back through the critic's inputs
    # (F_c) and the actor (2 F_a)
    return 4 * f_actor + 6 * f_critic


def score_flops(k: int, n: int, hidden: int = 256, spec: EnvSpec = SPEC) -> float:
    """Matmul FLOPs of scoring n transitions with all k critic heads (the trunk once)."""
    n_in = spec.obs_dim + spec.goal_dim + spec.act_dim
    return 2.0 * n * (n_in * hidden + hidden * hidden + k * (hidden * hidden + hidden))


def matmul_peak(seconds: float, dtype: torch.dtype = torch.float32,
                device: torch.device | str = "cpu") -> float:
    """GFLOP/s of a plain [4096, 256] x [256, 256] matmul in `dtype`: a ceiling for layers
    256 wide."""
    a = torch.randn(4096, 256, device=device, dtype=dtype)
    w = torch.randn(256, 256, device=device, dtype=dtype)
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    return 2 * 4096 * 256 * 256 * rate(lambda: a @ w, seconds, sync) / 1e9


def rate(step: Callable[[], object], seconds: float, sync: Callable[[], None]) -> float:
    step()  # warm-up
    sync()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    sync()
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--batches", type=int, nargs="+", default=[64, 256])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"],
                   help="agent.precision: bfloat16 runs the matmuls in bfloat16 (AMX, GPUs)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    k = args.heads
    peak = matmul_peak(args.seconds, device=device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, "
          f"K = {k}; matmul peak {peak:.0f} GFLOP/s")
    print(f"| batch | precision | {' | '.join(f'{m} upd/s' for m in MODES)} "
          f"| batched / sequential "
          f"| batched / summed | batched GFLOP/update | batched GFLOP/s | % of matmul peak |")
    print("|---" * (len(MODES) + 7) + "|")
    for b in args.batches:
        batch = make_batch(k, b, rng)
        for precision in args.precision:
            rates = {}
            for mode in MODES:
                cfg = AgentConfig(heads=k, update=mode, precision=precision)
                agent = MultiHeadDDPG(SPEC, cfg, 0.98, device)
                rates[mode] = rate(lambda agent=agent, batch=batch: agent.update(batch),
                                   args.seconds, sync)
            gflop = update_flops(k, b) / 1e9
            achieved = gflop * rates["batched"]
            print(f"| {b} | {precision} | {' | '.join(f'{rates[m]:.1f}' for m in MODES)} "
                  f"| {rates['batched'] / rates['sequential']:.2f}x "
                  f"| {rates['batched'] / rates['summed']:.2f}x | {gflop:.3f} | {achieved:.0f} "
                  f"| {100 * achieved / peak:.0f}% |", flush=True)


if __name__ == "__main__":
    main()
