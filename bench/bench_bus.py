"""The cost of the bus: the replay over Zenoh on loopback, shared memory on and off.

Run by hand:  python bench/bench_bus.py [--inserts 40] [--samples 200] [--updates 60]
                                       [--settings on-none off-none on-fsync] [--actor-epochs 2]

For each setting (`--settings`: shared memory on or off, episode log none or fsynced) a fresh
in-process router and a `bher-replay` process (FetchReach, K = 8, B = 256, rate limiter opened
wide so nothing waits) are started, then this process measures:
- insert throughput: inserts of 8 FetchReach episodes (400 transitions) each, acknowledged;
- sample latency: one K x B = 8 x 256 minibatch per query, p50 and p99;
- learner updates/s: sample over the bus + decode + the batched update, against the same
  update loop fed from an in-memory ReplayCore (the ratio is the bus's cost).
Then a short `bher run --env FetchReach` (`--actor-epochs`, 0 to skip it) measures the actors'
env steps/s inside the distributed run against the raw environment with random actions.
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bher.common.bus import session as bus
from bher.common.bus.codec import decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import decode_batch, encode_insert, encode_sample_request
from bher.common.config.settings import build_config, with_derived
from bher.common.envs.registry import make_env
from bher.common.types import EnvSpec, Episodes
from bher.learner.ddpg import MultiHeadDDPG
from bher.replay.core import ReplayCore

K, B, T, E = 8, 256, 50, 8
SETTINGS = {"on-none": (True, False), "off-none": (False, False), "on-fsync": (True, True)}
"""(shared memory, durable episode log) by name."""


class _Exited:
    """A stop event for request_until_served that is set once `proc` has exited, so that a
    replay that dies at start-up ends the bench instead of being waited for forever."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc

    def is_set(self) -> bool:
        return self.proc.poll() is not None

    def wait(self, seconds: float) -> None:
        time.sleep(seconds)


def episodes(spec: EnvSpec, rng: np.random.Generator) -> Episodes:
    return Episodes(o=rng.normal(size=(E, T + 1, spec.obs_dim)).astype(np.float32),
                    ag=rng.normal(size=(E, T + 1, spec.goal_dim)).astype(np.float32),
                    g=rng.normal(size=(E, T, spec.goal_dim)).astype(np.float32),
                    u=rng.uniform(-1, 1, (E, T, spec.act_dim)).astype(np.float32),
                    success=np.zeros(E, np.float32))


def bus_round(shm: bool, persist: bool, spec: EnvSpec,
              args: argparse.Namespace) -> dict[str, float]:
    router, endpoint = bus.open_router(shm=shm)
    data = tempfile.mkdtemp(prefix="bench-replay-")
    cmd = [sys.executable, "-m", "bher.replay.main", "--connect", endpoint, "--no-multicast",
           "--run", "bench", "--env", "FetchReach", "--tolerance", "1e9", "--heads", str(K),
           "--batch-size", str(B), "--log-level", "WARNING"] + ([] if shm else ["--no-shm"])
    cmd += ["--data-dir", data] if persist else ["--no-persist"]
    replay = subprocess.Popen(cmd)
    session = bus.open_session(bus.BusOptions(mode="client", connect=[endpoint],
                                              multicast=False, shm=None if shm else False))
    keys, rng, out = Keys("bench"), np.random.default_rng(0), {}
    exited = _Exited(replay)
    try:
        payloads = [encode_insert("bench", "b", i, list(range(E)), episodes(spec, rng), 0)
                    for i in range(args.inserts + 2)]
        try:
            for p in payloads[:2]:
                bus.request_until_served(session, keys.insert("bench"), p, 30.0, exited,
                                         "replay", _quiet())
        except InterruptedError:
            raise SystemExit(f"bher-replay exited ({replay.returncode}) before it answered: "
                             f"{shlex.join(cmd)}") from None
        t0, key = time.perf_counter(), keys.insert("bench")
        for p in payloads[2:]:
            assert decode(bus.request(session, key, p, 30.0))["type"] == "insert_ok"
        out["insert_tr_s"] = args.inserts * E * T / (time.perf_counter() - t0)
        req = encode_sample_request("bench", K, B)
        lat = []
        for _ in range(args.samples):
            t = time.perf_counter()
            raw = bus.request(session, keys.sample, req, 30.0)
            decode_batch(decode(raw), spec, K, B)
            lat.append((time.perf_counter() - t) * 1e3)
        lat.sort()
        out["p50_ms"] = statistics.median(lat)
        out["p99_ms"] = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        out["batch_kib"] = len(raw) / 1024
        agent = MultiHeadDDPG(spec, build_config("FetchReach").agent, 0.98)
        t0 = time.perf_counter()
        for _ in range(args.updates):
            batch, norm, _ = decode_batch(decode(bus.request(session, keys.sample, req, 30.0)),
                                          spec, K, B)
            agent.set_normalizer(norm["o"], norm["g"])
            agent.update(batch)
        out["bus_upd_s"] = args.updates / (time.perf_counter() - t0)
    finally:
        session.close()
        replay.terminate()
        replay.wait(timeout=20)
        router.close()
    return out


def memory_updates(spec: EnvSpec, env, args: argparse.Namespace) -> float:
    cfg = with_derived(build_config("FetchReach", overrides={"batch_size": B}), T)
    core = ReplayCore(cfg, spec, env.compute_reward, 0)
    rng = np.random.default_rng(0)
    for _ in range(args.inserts + 2):
        core.insert(episodes(spec, rng))
    agent = MultiHeadDDPG(spec, cfg.agent, 0.98)
    core.refill(lambda tr: np.zeros(tr.r.shape[0]))
    t0 = time.perf_counter()
    for _ in range(args.updates):
        agent.set_normalizer(core.o_stats.state_dict(), core.g_stats.state_dict())
        agent.update(core.sample(K, B))
    return args.updates / (time.perf_counter() - t0)


def _quiet():
    import logging

    return logging.getLogger("bench")


def actor_round(env, epochs: int) -> tuple[float, float]:
    from bher.app.launch import Launcher

    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n = 2000
    t0 = time.perf_counter()
    for i in range(n):
        env.step(rng.uniform(-1, 1, env.action_dim))
        if (i + 1) % T == 0:
            env.reset()
    raw = n / (time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d:
        cfg = build_config("FetchReach", overrides={"out": str(Path(d) / "r"), "epochs": epochs,
                                                    "n_test_rollouts": 2})
        out = Launcher(cfg, actors=2, progress=False).run()
    per_actor = [statistics.median(v) for v in out.actor_steps_per_s.values()]
    return raw, statistics.mean(per_actor)  # steps/s of one actor process (4 envs, 1 thread)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--inserts", type=int, default=40)
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--updates", type=int, default=60)
    p.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS),
                   help="the rounds, each named shared memory-episode log")
    p.add_argument("--actor-epochs", type=int, default=2,
                   help="epochs of the bher run that measures the actors (0: skip it)")
    args = p.parse_args()
    torch.set_num_threads(1)
    env = make_env("FetchReach")
    spec = EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u, T)
    settings = [SETTINGS[name] for name in args.settings]
    rows = {s: bus_round(*s, spec, args) for s in settings}
    mem = memory_updates(spec, env, args)
    print(f"\nreplay over Zenoh on loopback, FetchReach, K x B = {K} x {B} "
          f"({rows[settings[0]]['batch_kib']:.0f} KiB per minibatch), torch threads 1; inserts "
          "of 8 episodes, one at a time (each waits for its acknowledgement)")
    print(f"{'shm':<5} {'log':<6} {'insert tr/s':>12} {'sample p50 ms':>14} {'sample p99 ms':>14} "
          f"{'bus upd/s':>10} {'memory upd/s':>13} {'ratio':>6}")
    for (shm, persist), r in rows.items():
        print(f"{'on' if shm else 'off':<5} {'fsync' if persist else 'none':<6} "
              f"{r['insert_tr_s']:>12.0f} {r['p50_ms']:>14.2f} "
              f"{r['p99_ms']:>14.2f} {r['bus_upd_s']:>10.1f} {mem:>13.1f} "
              f"{r['bus_upd_s'] / mem:>6.2f}")
    if args.actor_epochs < 1:
        return
    raw, per_env = actor_round(env, args.actor_epochs)
    print("\nactor env steps/s inside `bher run --env FetchReach` (one actor process, 4 heads "
          "in lock-step), against one raw env with random actions")
    print(f"{'raw steps/s':>12} {'in-run steps/s':>15} {'ratio':>6}")
    print(f"{raw:>12.0f} {per_env:>15.0f} {per_env / raw:>6.2f}")


if __name__ == "__main__":
    main()
