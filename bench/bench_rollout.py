"""Env steps per second: a rollout with policy inference against the raw simulator.

Run by hand:
    python bench/bench_rollout.py [--env FetchReach HandReach ...] [--heads 8] [--episodes 4]
                                  [--repeats 3] [--profile]

Columns, all in env steps per second of one process (one core):
  library   the gymnasium env as the library ships it (made by gym.make as GymGoalEnv makes
            it), one env, pre-drawn uniformly random actions; '-' where bher drives no
            library env
  bare      the underlying simulator alone, one env, pre-drawn uniformly random actions: the
            same gymnasium env with the robot joint lookups indexed once, as bher steps it
            (same observations to the bit; envs/indexed_utils.py), or for
            SawyerReach / SawyerDoor MuJoCo's mj_step on the scene bher drives (the mocap
            targets those actions give, set, then SUBSTEPS steps); Point2DLargeEnv has none
            (it is numpy only)
  bare xK   the same with K envs stepped in lock-step, as a rollout steps them: what K
            simulators sharing one core's caches cost before any policy
  wrapper   one env through bher's GoalEnv (`make_env(...).step`), random actions
  rollout   the Rollouts of `bher train` and of the actor processes: K environments in
            lock-step, one policy evaluation per step for all rows (row i played by head i),
            exploration noise, episode arrays filled
  ratio     rollout / bare (rollout / wrapper where there is no bare env)
  vs lib    rollout / library
  act us    microseconds per step (all K rows) in Policy.act, exploration noise included:
            inside the fastest timed rollout, then alone (the same call on one step's inputs,
            contiguous arrays where the rollout passes strided views, repeated T times: its
            weights and code hot in the caches; the best of 20 x `--repeats` such runs, since
            a run is short enough for a neighbour's burst to spoil a few of them)

A second table prices the per-row noise streams: Policy.act draws each row's noise from the
row's own generator (a Python loop of 3 draws per row, so that a head's stream does not depend
on its neighbours). "one draw" is the same act with the same operations but all rows' noise
drawn by one generator in 3 vectorized calls (not bher's numbers: a measure of the loop only):
  rollout / 1-draw    rollout steps/s with per-row generators (as above) / with one draw,
                      the two rollouts interleaved like the other loops
  act us / 1-draw us  Policy.act's us per step inside the fastest rollout of each
  greedy, per-row, 1-draw   us per call alone (as "alone" above): the noise-free network,
                      act with per-row generators, act with one draw; interleaved
  act/1-draw          per-row / 1-draw alone: what the loop multiplies act's cost by
  loop us             per-row - 1-draw alone: the loop's own microseconds per step

Every loop resets its envs every T steps. Each figure is the best of `--repeats` timed runs,
the runs of the four loops interleaved, so a neighbour's load on a shared machine shows up as
noise in every column rather than as a bias in one. `--profile` prints the top of a cProfile
of one rollout per env.
"""

from __future__ import annotations

import argparse
import collections
import cProfile
import os
import pstats
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from timing import time_calls

from bher.actor.rollout import Rollouts
from bher.common.config.settings import AgentConfig
from bher.common.envs.base import env_spec
from bher.common.envs.registry import entry, make_env
from bher.common.nets.policy import Policy, RowSlots

Loop = Callable[[], int]  # runs, returns the env steps it took


def _lockstep(sims: list[tuple[Callable[[], Any], Callable[[int], Any]]], t_max: int,
              steps: int) -> Loop:
    """(reset, step(i)) pairs stepped in lock-step, `steps` env steps in all."""
    rounds = steps // len(sims)

    def loop() -> int:
        for reset, _ in sims:
            reset()
        for t in range(rounds):
            for _, step in sims:
                step(t)
            if (t + 1) % t_max == 0:
                for reset, _ in sims:
                    reset()
        return rounds * len(sims)

    return loop


def _wrapper_sim(name: str, steps: int, rng: np.random.Generator) -> tuple[Any, Any, Any]:
    env = make_env(name, seed=0)
    actions = rng.uniform(-env.max_u, env.max_u, (steps, env.action_dim))
    return env.reset, lambda t: env.step(actions[t]), env.close


def _gym_sim(gym_id: str, t_max: int, steps: int, rng: np.random.Generator,
             indexed: bool = True) -> tuple[Any, Any, Any]:
    import gymnasium as gym

    from bher.common.envs.gym_goal import register_robotics
    from bher.common.envs.indexed_utils import index_robot_lookups

    register_robotics()
    env = gym.make(gym_id, max_episode_steps=t_max, disable_env_checker=True)
    if indexed:
        index_robot_lookups(env.unwrapped)
    env.reset(seed=0)
    high = float(env.action_space.high[0])
    actions = rng.uniform(-high, high, (steps, env.action_space.shape[0])).astype(np.float32)
    return env.reset, lambda t: env.step(actions[t]), env.close


def _sawyer_sim(name: str, steps: int, rng: np.random.Generator) -> tuple[Any, Any, Any]:
    """MuJoCo alone on the scene the wrapper drives: what a step costs without any Python."""
    import mujoco

    env: Any = make_env(name, seed=0)
    env.reset()  # settles the start state once
    m, d, start = env._model, env._data, env._start
    t_max, substeps = env.max_episode_steps, env.SUBSTEPS
    targets = np.empty((steps, 3))  # the mocap targets random actions give, by the env's rule
    for i, a in enumerate(rng.uniform(-env.max_u, env.max_u, (steps, env.action_dim))):
        if i % t_max == 0:
            d.mocap_pos[:] = start[3]
        d.mocap_pos[0] = np.clip(env._move(a), env.HAND_LOW, env.HAND_HIGH)
        targets[i] = d.mocap_pos[0]

    def reset() -> None:
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.act[:], d.mocap_pos[:], d.mocap_quat[:], d.ctrl[:] = start
        mujoco.mj_forward(m, d)

    def step(t: int) -> None:
        d.mocap_pos[0] = targets[t]
        mujoco.mj_step(m, d, nstep=substeps)

    return reset, step, env.close


def _bare_sim(name: str, t_max: int, steps: int,
              rng: np.random.Generator) -> tuple[Any, Any, Any] | None:
    e = entry(name)
    if e is not None and e.gym_id:
        return _gym_sim(e.gym_id, t_max, steps, rng)
    if e is not None and e.name in ("SawyerReach", "SawyerDoor"):  # the mocap-driven scenes
        return _sawyer_sim(e.name, steps, rng)
    return None


def _one_draw_act(policy: Policy, rng: np.random.Generator) -> Callable[..., np.ndarray]:
    """Policy.act's explore branch with every row's noise drawn by `rng` in three vectorized
    calls instead of by each row's generator (the `rngs` argument is ignored): the same
    operations on the same shapes, so that the difference in time is the per-row loop's."""
    max_u, noise_eps, random_eps = policy.spec.max_u, policy.cfg.noise_eps, policy.cfg.random_eps

    def act(o: np.ndarray, g: np.ndarray, heads: np.ndarray, explore: bool,
            rngs: Any = None, slots: RowSlots | None = None) -> np.ndarray:
        u = policy.greedy(o, g, heads, slots)
        if not explore:
            return u
        noisy = rng.standard_normal(u.shape)
        random_u = rng.uniform(-max_u, max_u, u.shape)
        take = rng.random((len(u), 1))
        noisy *= noise_eps * max_u
        noisy += u
        np.minimum(np.maximum(noisy, -max_u, out=noisy), max_u, out=noisy)
        np.copyto(noisy, random_u, where=take < random_eps)
        return noisy.astype(np.float32)

    return act


def _act_alone(worker: Rollouts, act: Callable[..., np.ndarray],
               repeats: int) -> dict[str, float]:
    """Microseconds per call on one step's inputs, each called T times in a row, the three
    interleaved, the best of 20 x `repeats` such runs: "greedy" (no noise), "per-row" (`act`,
    Policy.act, with a generator per row, as a rollout calls it) and "1-draw" (the same with one
    draw)."""
    policy, spec, n = worker.policy, worker.policy.spec, worker.rows
    rng = np.random.default_rng(0)
    o = rng.normal(size=(n, spec.obs_dim)).astype(np.float32)
    g = rng.normal(size=(n, spec.goal_dim)).astype(np.float32)
    rngs = [np.random.default_rng(i) for i in range(n)]
    one = _one_draw_act(policy, np.random.default_rng(n))
    calls: dict[str, Callable[[], Any]] = {
        "greedy": lambda: policy.greedy(o, g, worker.heads),
        "per-row": lambda: act(o, g, worker.heads, True, rngs),
        "1-draw": lambda: one(o, g, worker.heads, True),
    }
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(20 * repeats):
        for key, call in calls.items():
            t0 = time.perf_counter()
            for _ in range(worker.horizon):
                call()
            best[key] = min(best[key], 1e6 * (time.perf_counter() - t0) / worker.horizon)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", nargs="+",
                   default=["FetchReach", "HandReach", "SawyerReach", "Point2DLargeEnv"])
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--episodes", type=int, default=4, help="episodes per env (per head)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per loop; best is kept")
    p.add_argument("--threads", type=int, default=1, help="torch threads (actors use 1)")
    p.add_argument("--profile", action="store_true", help="cProfile one rollout per env")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    k = args.heads
    print(f"torch threads {args.threads}, {k} heads, {args.episodes} episodes x {k} envs "
          f"per timed run, best of {args.repeats}; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} cpus")
    print(f"{'env':<16} {'library':>7} {'bare':>7} {'bare xK':>8} {'wrapper':>8} {'rollout':>8} "
          f"{'ratio':>6} {'vs lib':>6} {'act us':>7} {'alone':>6}")
    profiles = []
    act_rows: list[str] = []  # the second table's, printed after the first
    for name in args.env:
        rng = np.random.default_rng(0)
        env = make_env(name, seed=0)
        t_max = env.max_episode_steps
        steps = args.episodes * t_max * k
        closers: list[Callable[[], Any]] = [env.close]
        loops: dict[str, Loop] = {}
        e = entry(name)
        if e is not None and e.gym_id:
            lib = _gym_sim(e.gym_id, t_max, steps, rng, indexed=False)
            closers.append(lib[2])
            loops["library"] = _lockstep([lib[:2]], t_max, steps)
        first = _bare_sim(name, t_max, steps, rng)
        if first is not None:
            rest = [_bare_sim(name, t_max, steps // k, rng) for _ in range(k - 1)]
            sims = [first, *(s for s in rest if s is not None)]
            closers += [c for _, _, c in sims]
            loops["bare"] = _lockstep([(r, s) for r, s, _ in sims[:1]], t_max, steps)
            loops["bare xK"] = _lockstep([(r, s) for r, s, _ in sims], t_max, steps)
        reset, step, close = _wrapper_sim(name, steps, rng)
        closers.append(close)
        loops["wrapper"] = _lockstep([(reset, step)], t_max, steps)
        envs = [make_env(name) for _ in range(k)]
        worker = Rollouts(envs, Policy(env_spec(env), AgentConfig(heads=k)),
                               list(range(k)), seed=0)
        closers.append(worker.close)
        worker.generate(explore=True)  # warm-up
        act = worker.policy.act
        act_s: collections.Counter = collections.Counter()  # Policy.act's seconds in a run
        untime = time_calls(worker.policy, "act", "act", act_s)
        one_draw = types.SimpleNamespace(act=_one_draw_act(worker.policy,
                                                           np.random.default_rng(k)))
        time_calls(one_draw, "act", "act", act_s)

        def rollout(worker: Rollouts = worker) -> int:
            for _ in range(args.episodes):
                worker.generate(explore=True)
            return args.episodes * worker.rows * worker.horizon

        def rollout_one_draw(worker: Rollouts = worker,
                             one: Callable[..., np.ndarray] = one_draw.act) -> int:
            per_row = worker.policy.act
            worker.policy.act = one  # type: ignore[method-assign]
            try:
                return rollout(worker)
            finally:
                worker.policy.act = per_row  # type: ignore[method-assign]

        loops["rollout"] = rollout
        loops["rollout 1-draw"] = rollout_one_draw
        best = dict.fromkeys(loops, 0.0)
        act_in = dict.fromkeys(("rollout", "rollout 1-draw"), 0.0)  # act's us per step in the
        for _ in range(args.repeats):                                 # fastest run of each
            for key, loop in loops.items():
                act_s.clear()
                t0 = time.perf_counter()
                n = loop()
                r = n / (time.perf_counter() - t0)
                if r > best[key]:
                    best[key] = r
                    if key in act_in:
                        act_in[key] = 1e6 * act_s["act"] * k / n
        untime()
        alone = _act_alone(worker, act, args.repeats)
        raw = best.get("bare") or best["wrapper"]
        cells = [f"{best[c]:>{w}.0f}" if c in best else f"{'-':>{w}}"
                 for c, w in (("library", 7), ("bare", 7), ("bare xK", 8), ("wrapper", 8),
                              ("rollout", 8))]
        vs_lib = f"{best['rollout'] / best['library']:>5.2f}x" if "library" in best else f"{'-':>6}"
        print(f"{name:<16} {' '.join(cells)} {best['rollout'] / raw:>5.2f}x {vs_lib} "
              f"{act_in['rollout']:>7.0f} {alone['per-row']:>6.0f}", flush=True)
        act_rows.append(
            f"{name:<16} {best['rollout']:>8.0f} {best['rollout 1-draw']:>7.0f} "
            f"{best['rollout'] / best['rollout 1-draw']:>6.3f} {act_in['rollout']:>7.0f} "
            f"{act_in['rollout 1-draw']:>9.0f} {alone['greedy']:>6.0f} {alone['per-row']:>7.0f} "
            f"{alone['1-draw']:>6.0f} {alone['per-row'] / alone['1-draw']:>9.2f}x "
            f"{alone['per-row'] - alone['1-draw']:>7.0f}")
        if args.profile:
            prof = cProfile.Profile()
            prof.runcall(worker.generate, explore=True)
            profiles.append((name, prof))
        for c in closers:
            c()
    print(f"\nPolicy.act's per-row noise generators against one vectorized draw "
          f"(us per step of {k} rows)")
    print(f"{'env':<16} {'rollout':>8} {'1-draw':>7} {'ratio':>6} {'act us':>7} "
          f"{'1-draw us':>9} {'greedy':>6} {'per-row':>7} {'1-draw':>6} {'act/1-draw':>10} "
          f"{'loop us':>7}")
    print("\n".join(act_rows), flush=True)
    for name, prof in profiles:
        print(f"\n--- {name}: one rollout ({k} envs x T steps), by own time ---")
        pstats.Stats(prof).sort_stats("tottime").print_stats(14)


if __name__ == "__main__":
    main()
