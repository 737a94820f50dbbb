"""Learner updates per second of the three optimizer steps, and the batched form's FLOP rate.

Run by hand:  python bench/bench_learner.py [--heads 8] [--batches 64 256] [--seconds 5]
                                            [--threads N] [--device cpu|cuda]
                                            [--precision float32 bfloat16]
                                            [--env FetchReach] [--modes sequential ...]

The dimensions of `--env` (FetchReach by default) and the authors' network (2 shared
layers + 1 per head, 256 wide).
One update = every head's critic and actor stepped once on its own minibatch ([K, B, ...]):
- sequential: the authors' loop, head by head (the reference semantics);
- batched: the same K per-head Adam optimizers, gradients from one batched pass;
- summed: the K losses summed into one Adam step (the trunk takes one step).
The FLOPs of one update are its matmuls, counted from the layer sizes (`update_flops`: the
target pass, the critic's forward and backward, the actor's forward, the critic's forward
and its input-gradient pass, the actor's backward); "matmul peak" is a plain
[4096, 256] x [256, 256] float32 matmul timed in the same process, a ceiling for layers this
wide. Like the bher command, the bench sets GOMP_SPINCOUNT to 10 000 unless GOMP_SPINCOUNT or
OMP_WAIT_POLICY is set (app/openmp.py).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from bher.app.openmp import default_openmp_spin

default_openmp_spin()  # as the bher command sets it, before torch loads

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bher.common.config.settings import AgentConfig  # noqa: E402
from bher.common.envs.registry import spec_for  # noqa: E402
from bher.common.types import Batch, EnvSpec, Transitions  # noqa: E402
from bher.learner.ddpg import MultiHeadDDPG  # noqa: E402

SPEC = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)
MODES = ("sequential", "batched", "summed")


def make_batch(k: int, b: int, rng: np.random.Generator, spec: EnvSpec = SPEC) -> Batch:
    tr = Transitions(o=rng.normal(size=(k, b, spec.obs_dim)).astype(np.float32),
                     g=rng.normal(size=(k, b, spec.goal_dim)).astype(np.float32),
                     u=rng.uniform(-1, 1, (k, b, spec.act_dim)).astype(np.float32),
                     r=-(rng.random((k, b)) < 0.5).astype(np.float32),
                     o2=rng.normal(size=(k, b, spec.obs_dim)).astype(np.float32),
                     relabeled=np.ones((k, b), bool))
    return Batch(tr, np.ones((k, b), np.float32))


def layers(n_in: int, n_out: int, hidden: int = 256,
           shared_layers: int = 2) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """(in, out) of the trunk's layers and of one head's (its hidden layer and output)."""
    trunk = [(n_in if i == 0 else hidden, hidden) for i in range(shared_layers)]
    width = hidden if shared_layers else n_in
    return trunk, [(width, hidden), (hidden, n_out)]


def _macs(sizes: list[tuple[int, int]]) -> int:
    return sum(i * o for i, o in sizes)


def update_flops(k: int, b: int, hidden: int = 256, spec: EnvSpec = SPEC,
                 shared_layers: int = 2) -> float:
    """Matmul FLOPs of one update of every head (2 per multiply-add)."""
    def forward(n_in: int, n_out: int) -> float:  # every head: the trunk, then its own layers
        trunk, head = layers(n_in, n_out, hidden, shared_layers)
        return 2.0 * k * b * (_macs(trunk) + _macs(head))

    f_actor = forward(spec.obs_dim + spec.goal_dim, spec.act_dim)
    f_critic = forward(spec.obs_dim + spec.goal_dim + spec.act_dim, 1)
    # targets F_a + F_c; critic 3 F_c; actor F_a + F_c, then back through the critic's inputs
    # (F_c) and the actor (2 F_a). It counts the first layers' input gradients, which are
    # not computed (about 3% for HandReach).
    return 4 * f_actor + 6 * f_critic


def score_flops(k: int, n: int, hidden: int = 256, spec: EnvSpec = SPEC,
                shared_layers: int = 2) -> float:
    """Matmul FLOPs of scoring n transitions with all k critic heads (the trunk once)."""
    trunk, head = layers(spec.obs_dim + spec.goal_dim + spec.act_dim, 1, hidden, shared_layers)
    return 2.0 * n * (_macs(trunk) + k * _macs(head))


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
    p.add_argument("--env", default="FetchReach", help="whose dimensions the networks take")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES,
                   help="optimizer steps to time (the ratios need batched and the other)")
    args = p.parse_args()
    spec = spec_for(args.env)  # the registry's dimensions, no simulator started
    modes = list(args.modes)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    k = args.heads
    peak = matmul_peak(args.seconds, device=device)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {device}, "
          f"{args.env} dimensions, K = {k}; matmul peak {peak:.0f} GFLOP/s")
    print(f"| batch | precision | {' | '.join(f'{m} upd/s' for m in modes)} "
          f"| batched / sequential "
          f"| batched / summed | batched GFLOP/update | batched GFLOP/s | % of matmul peak |")
    print("|---" * (len(modes) + 7) + "|")
    for b in args.batches:
        batch = make_batch(k, b, rng, spec)
        for precision in args.precision:
            rates = {}
            for mode in modes:
                cfg = AgentConfig(heads=k, update=mode, precision=precision)
                agent = MultiHeadDDPG(spec, cfg, 0.98, device)
                rates[mode] = rate(lambda agent=agent, batch=batch: agent.update(batch),
                                   args.seconds, sync)
            gflop = update_flops(k, b, spec=spec) / 1e9
            batched = rates.get("batched", float("nan"))
            achieved = gflop * batched

            def ratio(other: str, batched: float = batched, rates: dict = rates) -> str:
                return f"{batched / rates[other]:.2f}x" if other in rates else "-"

            print(f"| {b} | {precision} | {' | '.join(f'{rates[m]:.1f}' for m in modes)} "
                  f"| {ratio('sequential')} | {ratio('summed')} | {gflop:.3f} | {achieved:.0f} "
                  f"| {100 * achieved / peak:.0f}% |", flush=True)


if __name__ == "__main__":
    main()
