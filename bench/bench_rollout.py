"""Env steps per second: a rollout with policy inference against the raw env with random actions.

Run by hand:  python bench/bench_rollout.py [--env FetchReach] [--heads 8] [--episodes 4]

"raw" steps one environment with uniformly random actions and nothing else; "rollout" is the
RolloutWorker of `bher train`: K environments in lock-step, one batched policy forward per step
for all heads, exploration noise, episode arrays filled.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bher.actor.rollout import RolloutWorker
from bher.common.config.settings import AgentConfig
from bher.common.envs.base import env_spec
from bher.common.envs.registry import make_env
from bher.common.nets.policy import Policy


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", nargs="+", default=["Point2DLargeEnv", "FetchReach"])
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--episodes", type=int, default=4, help="episodes per env (per head)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (actors use 1)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads {args.threads}, {args.heads} heads")
    print(f"{'env':<18} {'raw steps/s':>12} {'rollout steps/s':>16} {'ratio':>7}")
    for name in args.env:
        env = make_env(name, seed=0)
        rng = np.random.default_rng(0)
        steps = args.episodes * env.max_episode_steps * args.heads // 2
        env.reset()
        t0 = time.perf_counter()
        for i in range(steps):
            env.step(rng.uniform(-env.max_u, env.max_u, env.action_dim))
            if (i + 1) % env.max_episode_steps == 0:
                env.reset()
        raw = steps / (time.perf_counter() - t0)
        envs = [make_env(name) for _ in range(args.heads)]
        worker = RolloutWorker(envs, Policy(env_spec(env), AgentConfig(heads=args.heads)),
                               list(range(args.heads)), seed=0)
        worker.generate(explore=True)  # warm-up
        t0 = time.perf_counter()
        for _ in range(args.episodes):
            worker.generate(explore=True)
        roll = args.episodes * args.heads * env.max_episode_steps / (time.perf_counter() - t0)
        print(f"{name:<18} {raw:>12.0f} {roll:>16.0f} {roll / raw:>6.2f}x")
        worker.close()
        env.close()


if __name__ == "__main__":
    main()
