"""Milliseconds to score one cycle's refill of B_h (Q variance across the K critic heads).

Run by hand:  python bench/bench_score.py [--rows 81920] [--threads 0 1] [--repeats 7]
                                          [--chunks 256 1024 4096]
                                          [--precision float32 bfloat16]

HandReach's dimensions and the preset's network (K = 8, 256 wide): the refill scores
batch x updates x K = 81 920 transitions per cycle. For each precision and torch thread
count it times `q_variance` (rows `chunk` at a time, without autograd, buffers reused)
against the plain form in the same process: the critic's batched forward on the input
repeated for every head, all rows at once, under the same autocast. Medians of
`--repeats`; "ratio" is plain / chunked.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from bher.common.config.settings import AgentConfig
from bher.common.nets.device import precision_context
from bher.common.nets.networks import q_variance
from bher.common.nets.policy import make_critic, make_norm
from bher.common.types import EnvSpec

SPEC = EnvSpec(obs_dim=63, goal_dim=15, act_dim=20, max_u=1.0, horizon=50)
DEFAULT_THREADS = torch.get_num_threads()


def median_ms(f: Callable[[], object], repeats: int) -> float:
    f()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--rows", type=int, default=81920)
    p.add_argument("--threads", type=int, nargs="+", default=[0, 1],
                   help="torch threads (0: torch's default)")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--chunks", type=int, nargs="+", default=[256, 1024, 4096])
    p.add_argument("--precision", nargs="+", default=["float32", "bfloat16"],
                   choices=("float32", "bfloat16"))
    args = p.parse_args()
    cfg = AgentConfig(heads=8)
    torch.manual_seed(0)
    critic, norm = make_critic(SPEC, cfg), make_norm(SPEC, cfg)
    rng = np.random.default_rng(0)
    n = args.rows
    o = torch.as_tensor(rng.normal(size=(n, SPEC.obs_dim)), dtype=torch.float32)
    g = torch.as_tensor(rng.normal(size=(n, SPEC.goal_dim)), dtype=torch.float32)
    u = torch.as_tensor(rng.uniform(-1, 1, (n, SPEC.act_dim)), dtype=torch.float32)
    k = cfg.heads

    def plain() -> torch.Tensor:
        with torch.no_grad():
            q = critic(norm(o, g).expand(k, -1, -1), u.expand(k, -1, -1))
            return q.var(dim=0, unbiased=False)

    cpu = torch.device("cpu")
    print(f"# scoring {n} transitions, K = {k}, HandReach dimensions: median ms of "
          f"{args.repeats}\n")
    chunk_cols = " | ".join(f"chunk {c}" for c in args.chunks)
    print(f"| precision | torch threads | plain | {chunk_cols} | ratio (best chunk) |")
    print("|---|---|---|" + "---|" * (len(args.chunks) + 1))
    for precision in args.precision:
        for threads in args.threads:
            torch.set_num_threads(threads or DEFAULT_THREADS)
            with precision_context(cpu, precision):
                base = median_ms(plain, args.repeats)
                chunked = [median_ms(lambda c=c: q_variance(critic, norm, o, g, u, chunk=c),
                                     args.repeats) for c in args.chunks]
            cells = " | ".join(f"{t:.0f}" for t in chunked)
            print(f"| {precision} | {torch.get_num_threads()} | {base:.0f} | {cells} | "
                  f"{base / min(chunked):.2f} |", flush=True)


if __name__ == "__main__":
    main()
