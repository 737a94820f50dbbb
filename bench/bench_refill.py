"""Wall time of one asynchronous refill of B_h against the replay's scorer threads (W).

Run by hand:  python bench/bench_refill.py [--env HandReach] [--workers 1 2] [--repeats 5]

The replay's own pieces (bher.replay.replay.Replay with --scorer-workers W, the env's preset,
K = 8, one torch thread as every bher process): B_o holds random episodes of the env's shapes;
each repeat draws one refill (the preset's batch x updates x K transitions: 81 920 for
HandReach, 2 560 for FetchReach) in the serve thread's slices and waits for the scorers, as the
serve loop would with nothing else to do. Printed per W: the median wall time of a refill and
the serve thread's share of it (drawing the slices and pushing the result), i.e. what W threads
take off the serve thread and how the scoring spreads over cores where cores are free.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", default="HandReach")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    if any(w < 1 for w in args.workers) or args.repeats < 1:
        p.error("--workers and --repeats must be >= 1")
    torch.set_num_threads(1)

    from bher.common.bus.messages import InsertRequest
    from bher.common.config.settings import build_config, rows_for, with_derived
    from bher.common.envs.registry import make_env, spec_for
    from bher.common.nets.policy import make_critic
    from bher.common.types import Episodes
    from bher.replay.replay import Replay

    spec = spec_for(args.env)
    env = make_env(args.env)
    cfg = with_derived(build_config(args.env, overrides={"random_init": 0}), spec.horizon)
    rng = np.random.default_rng(0)
    rows = rows_for(list(range(cfg.agent.heads)), cfg)
    t = spec.horizon

    def episodes(e: int) -> Episodes:
        return Episodes(o=rng.normal(size=(e, t + 1, spec.obs_dim)).astype(np.float32),
                        ag=rng.normal(size=(e, t + 1, spec.goal_dim)).astype(np.float32),
                        g=rng.normal(size=(e, t, spec.goal_dim)).astype(np.float32),
                        u=rng.uniform(-1, 1, (e, t, spec.act_dim)).astype(np.float32),
                        success=np.zeros(e, np.float32))

    print(f"# {args.env}: one refill of {cfg.refill()} transitions, K = {cfg.agent.heads}, "
          f"one torch thread, median of {args.repeats}\n")
    print("| scorer threads W | refill wall ms | serve thread ms (slices + push) |")
    print("|---|---|---|")
    critic = make_critic(spec, cfg.agent).state_dict()
    for w in args.workers:
        replay = Replay(cfg, spec, env.compute_reward, tolerance=1e9, scorer_workers=w)
        try:
            walls, serve = [], []
            for rep in range(args.repeats + 1):  # the first is a warm-up
                replay.store(InsertRequest("b", "b", rep, rows, episodes(len(rows)), rep))
                replay.offer_critic(critic, rep)  # a new critic version: a refill is allowed
                t0 = time.perf_counter()
                own = 0.0
                s0 = time.perf_counter()
                replay.sample(cfg.agent.heads, cfg.batch_size)  # begins it: the first slice
                own += time.perf_counter() - s0
                while replay.drawing:
                    s0 = time.perf_counter()
                    replay.poll()
                    own += time.perf_counter() - s0
                while True:
                    s0 = time.perf_counter()
                    done = replay.poll()
                    own += time.perf_counter() - s0
                    if done:
                        break
                    time.sleep(0.001)
                if rep:
                    walls.append(time.perf_counter() - t0)
                    serve.append(own)
            print(f"| {w} | {1e3 * statistics.median(walls):.0f} | "
                  f"{1e3 * statistics.median(serve):.0f} |")
        finally:
            replay.close()
    env.close()


if __name__ == "__main__":
    main()
