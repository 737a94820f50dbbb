"""HandReach by the finger its goal asks for: a checkpoint's test success per finger, and how
close the hand's joints can come to each kind of goal at all.

Run by hand:  python bench/bench_handreach_goals.py [RUN_DIR/checkpoint.pt ...]
                                  [--episodes 1000] [--reach-goals 24] [--starts 6]

A HandReach goal (gymnasium-robotics' HandReach-v3) is the five fingertips' positions: it
asks the thumb and one other finger (first, middle, ring or little) to meet at a point above
the palm, the other tips to stay where they start; one goal in ten asks every tip to stay.
Which finger a goal asks for is read from the goal: the non-thumb tip whose goal is farthest
from where it starts (none if every tip's is within 1 cm). Success is the env's own: the
15-d distance between the tips and the goal under 0.01 at the episode's last step.

- per checkpoint (a `bher train` / `bher experiment` run's `checkpoint.pt`): `--episodes`
  noise-free episodes (rounded up to whole rounds) played by the run's own evaluator, every
  head's rows in lock-step, on env streams seeded alike for every checkpoint; per finger its
  episodes, success and mean final distance, and the success over all of them, as played
  and weighted to the env's mix (0.225 a finger, 0.1 none).
- reach (`--reach-goals` N, 0 to skip): for N goals of each finger, the least 15-d distance
  any joint configuration within the joints' ranges and the fixed tendons' limits (which
  couple each finger's two distal joints) gets to the goal, by L-BFGS-B from the start pose
  and `--starts` - 1 random ones. Kinematics only: no dynamics, no contacts, so it bounds
  from below what a policy can reach; a local search, so a goal it calls out of reach may
  be just hard to find. Needs scipy (the test extra).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from bher.actor.build import make_evaluator
from bher.common.config.settings import from_dict, with_derived
from bher.common.envs.gym_goal import register_robotics
from bher.common.envs.registry import entry, spec_for
from bher.learner.build import make_learner
from bher.learner.checkpoint import load_checkpoint_file

FINGERS = ("ff", "mf", "rf", "lf")  # first, middle, ring, little; the goal's order, thumb last
SITES = tuple(f"robot0:S_{f}tip" for f in (*FINGERS, "th"))
KINDS = (*FINGERS, "none")
GOAL_SEED = 12345  # the goals' stream, the same for every checkpoint
MIX = {**{f: 0.9 / len(FINGERS) for f in FINGERS}, "none": 0.1}  # how the env draws goals


def asked_finger(achieved: np.ndarray, desired: np.ndarray) -> str:
    """The finger a goal asks to meet the thumb, from the goal and the tips' start."""
    moved = np.linalg.norm((desired - achieved).reshape(5, 3), axis=1)[:4]
    return FINGERS[int(np.argmax(moved))] if moved.max() > 0.01 else "none"


def success_by_finger(path: str, episodes: int) -> dict[str, list[float]]:
    """Per finger: [episodes, successes, summed final distance] of the checkpoint's policy,
    played by the run's own evaluator (every head's rows, noise-free)."""
    state = load_checkpoint_file(path)
    cfg = from_dict(state["config"])
    if cfg.env != "HandReach":
        raise SystemExit(f"{path} is a {cfg.env} run, not HandReach")
    spec = spec_for(cfg.env)
    cfg = with_derived(cfg, spec.horizon)
    loop = make_learner(cfg, spec)
    loop.agent.load_state_dict(state["agent"])
    cfg.seed = GOAL_SEED  # the evaluator's env streams: the same for every run's checkpoint
    evaluator = make_evaluator(cfg, spec)
    evaluator.policy.load_weights(loop.agent.actor_state(), loop.agent.norm_state(), 0)
    out = {k: [0.0, 0.0, 0.0] for k in KINDS}
    try:
        for _ in range(-(-episodes // evaluator.rows)):
            ep = evaluator.generate(explore=False)
            for ag, g, success in zip(ep.ag, ep.g, ep.success, strict=True):
                row = out[asked_finger(ag[0], g[0])]
                row[0] += 1
                row[1] += float(success)
                row[2] += float(np.linalg.norm(ag[-1] - g[-1]))
    finally:
        evaluator.close()
    return out


class HandKinematics:
    """HandReach's hand without dynamics: fingertip positions of a joint configuration."""

    def __init__(self) -> None:
        import mujoco  # a dependency of gymnasium-robotics

        register_robotics()
        hand_reach = entry("HandReach")
        assert hand_reach is not None and hand_reach.gym_id
        self.env = gym.make(hand_reach.gym_id, disable_env_checker=True)
        u: Any = self.env.unwrapped
        self.mj, self.model, self.data = mujoco, u.model, u.data
        m = self.model
        self.sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in SITES]
        joints = [j for j in range(m.njnt)
                  if mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j).startswith("robot0:")]
        self.qpos_at = np.array([m.jnt_qposadr[j] for j in joints])
        self.bounds = [(float(m.jnt_range[j][0]), float(m.jnt_range[j][1])) for j in joints]
        rows, lo, hi = [], [], []
        for t in range(m.ntendon):  # fixed tendons over the joints, with length limits
            if not m.tendon_limited[t]:
                continue
            row = np.zeros(len(joints))
            for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
                row[joints.index(m.wrap_objid[w])] = m.wrap_prm[w]
            rows.append(row)
            lo.append(m.tendon_range[t][0])
            hi.append(m.tendon_range[t][1])
        self.tendons, self.t_lo, self.t_hi = np.array(rows), np.array(lo), np.array(hi)

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(start joint positions, tips at the start, goal) of the goal `seed` draws."""
        o, _ = self.env.reset(seed=seed)
        self.qpos0 = self.data.qpos.copy()
        return self.qpos0[self.qpos_at].copy(), o["achieved_goal"], o["desired_goal"]

    def tips(self, q: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = self.qpos0
        self.data.qpos[self.qpos_at] = q
        self.mj.mj_kinematics(self.model, self.data)
        return np.concatenate([self.data.site_xpos[s] for s in self.sites])

    def excess(self, q: np.ndarray) -> float:
        """Squared length by which q breaks the tendons' limits (0 when it keeps them)."""
        length = self.tendons @ q
        return float(np.sum(np.maximum(0.0, length - self.t_hi) ** 2
                            + np.maximum(0.0, self.t_lo - length) ** 2))


def least_distance(hand: HandKinematics, q0: np.ndarray, goal: np.ndarray, starts: int,
                   rng: np.random.Generator) -> float:
    """The least distance to `goal` over the local searches' feasible end points."""
    from scipy.optimize import minimize

    cost: Callable[[np.ndarray], float] = lambda q: (  # noqa: E731
        float(np.sum((hand.tips(q) - goal) ** 2)) + 1e4 * hand.excess(q))
    lo, hi = np.array(hand.bounds).T
    best = np.inf
    for x0 in [q0, *(rng.uniform(lo, hi) for _ in range(starts - 1))]:
        q = minimize(cost, x0, method="L-BFGS-B", bounds=hand.bounds).x
        if hand.excess(q) < 1e-8:
            best = min(best, float(np.linalg.norm(hand.tips(q) - goal)))
    return best


def reach_by_finger(goals: int, starts: int) -> dict[str, list[float]]:
    hand = HandKinematics()
    found: dict[str, list[float]] = {f: [] for f in FINGERS}
    seed = 0
    while any(len(v) < goals for v in found.values()):
        q0, start, goal = hand.reset(seed)
        kind = asked_finger(start, goal)
        if kind in found and len(found[kind]) < goals:
            found[kind].append(least_distance(hand, q0, goal, starts,
                                              np.random.default_rng(seed)))
        seed += 1
    hand.env.close()
    return found


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("checkpoints", nargs="*", help="HandReach runs' checkpoint.pt files")
    p.add_argument("--episodes", type=int, default=1000, help="test episodes per checkpoint")
    p.add_argument("--reach-goals", type=int, default=24,
                   help="goals per finger for the kinematic search (0: skip it)")
    p.add_argument("--starts", type=int, default=6, help="local searches per goal")
    args = p.parse_args()
    if args.episodes < 1 or args.reach_goals < 0 or args.starts < 1:
        p.error("--episodes and --starts must be >= 1, --reach-goals >= 0")
    torch.set_num_threads(1)
    for path in args.checkpoints:
        res = success_by_finger(path, args.episodes)
        print(f"\n{path}: {args.episodes} noise-free episodes, goals from seed {GOAL_SEED}")
        print("| goal asks | episodes | success | mean final distance |")
        print("|---|---|---|---|")
        for kind, (n, s, d) in res.items():
            if n:
                print(f"| {kind} | {n:.0f} | {s / n:.2f} | {d / n:.4f} |")
        total = sum(r[0] for r in res.values())
        print(f"| all | {total:.0f} | {sum(r[1] for r in res.values()) / total:.2f} | |")
        if all(res[k][0] for k in KINDS):  # the played goals' mix drifts from the task's
            mixed = sum(MIX[k] * res[k][1] / res[k][0] for k in KINDS)
            print(f"| all, at the task's mix | | {mixed:.2f} | |")
    if args.reach_goals:
        found = reach_by_finger(args.reach_goals, args.starts)
        print(f"\nkinematic reach, {args.reach_goals} goals per finger, "
              f"{args.starts} searches each")
        print("| goal asks | goals | within 0.01 | least distance: median [min, max] |")
        print("|---|---|---|---|")
        for f, d in found.items():
            a = np.array(d)
            print(f"| {f} | {len(a)} | {int(np.sum(a < 0.01))} | "
                  f"{np.median(a):.4f} [{a.min():.4f}, {a.max():.4f}] |")


if __name__ == "__main__":
    main()
