"""Any registered gymnasium goal env (FetchReach, HandReach, HandManipulatePenRotate, FetchPush,
PointMaze, ...) behind the GoalEnv interface."""

from __future__ import annotations

import contextlib
import io
from functools import cache, partial
from typing import Any, cast

import gymnasium as gym
import numpy as np

from bher.common.envs.base import (
    DEFAULT_T,
    Obs,
    StepResult,
    action_bound,
    pop_seed,
)
from bher.common.envs.indexed_utils import index_robot_lookups


def _hand_manipulate_reward(env: Any, ag: np.ndarray, g: np.ndarray, info: Any) -> np.ndarray:
    """gymnasium-robotics' sparse HandManipulate reward, correctly vectorized.

    The library's own `_goal_distance` is only right for single goals when
    `ignore_z_target_rotation` is set (it writes `euler_a[2]`, i.e. batch row 2, and its
    `quat_mul` rejects inputs with more than 2 dims); this is the same formula over [..., 7].
    """
    from gymnasium_robotics.utils import rotations

    ag, g = np.asarray(ag, dtype=np.float64), np.asarray(g, dtype=np.float64)
    ok = np.ones(ag.shape[:-1], dtype=bool)
    if env.target_position != "ignore":
        ok &= np.linalg.norm(ag[..., :3] - g[..., :3], axis=-1) < env.distance_threshold
    if env.target_rotation != "ignore":
        qa, qb = ag[..., 3:], g[..., 3:]
        if env.ignore_z_target_rotation:
            euler_a = rotations.quat2euler(qa)
            euler_a[..., 2] = rotations.quat2euler(qb)[..., 2]
            qa = rotations.euler2quat(euler_a)
        # real part of qa * conj(qb), summed in the library's order
        w = qa[..., 0] * qb[..., 0] + qa[..., 1] * qb[..., 1]
        w = w + qa[..., 2] * qb[..., 2] + qa[..., 3] * qb[..., 3]
        ok &= 2 * np.arccos(np.clip(w, -1.0, 1.0)) < env.rotation_threshold
    return ok.astype(np.float32) - np.float32(1.0)


class GymGoalEnv:
    """Any registered gymnasium goal env (Dict observation + unwrapped.compute_reward).

    Used for FetchReach-v4 (gripper xyz, 0.05 m), HandReach-v3 (5 fingertip xyz, 0.01 m),
    HandManipulatePenRotate-v1 (pen pose, rotation within 0.1 rad ignoring z, position
    ignored) with the envs' own goals, thresholds and compute_reward (for sparse
    HandManipulate envs `_hand_manipulate_reward`, the same formula correctly vectorized),
    and for any other id, e.g. FetchPush-v4 or PointMaze_UMaze-v3.

    The reward convention is probed once at construction (compute_reward(g, g) versus
    far-away / perturbed goals): 0/-1 is kept, 1/0 (PointMaze) is shifted by -1, anything
    else (dense rewards) raises ValueError. The robotics envs' per-step joint lookups are
    indexed once (`indexed_utils`; same values to the bit). is_success is info["is_success"], else
    info["success"], else reward == 0. The env is made with max_episode_steps=T. If it
    terminates before T, the remaining steps repeat the last observation, reward and info
    (is_success unchanged) with terminated=True, so an episode always has exactly T steps.
    """

    def __init__(self, env_id: str, seed: int | None = None,
                 max_episode_steps: int = DEFAULT_T, name: str | None = None) -> None:
        register_robotics()  # gymnasium-robotics' ids, whichever env this is
        self.name = name or env_id
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        try:
            env = gym.make(env_id, max_episode_steps=max_episode_steps, disable_env_checker=True)
        except Exception as exc:
            raise ValueError(f"cannot make gymnasium env {env_id!r}: {exc}") from exc
        space, u = env.observation_space, cast(Any, env.unwrapped)
        keys = ("observation", "achieved_goal", "desired_goal")
        why = None
        if not (isinstance(space, gym.spaces.Dict) and all(k in space.spaces for k in keys)):
            why = f"its observation space is not a Dict with keys {keys} (got {space})"
        elif not callable(getattr(u, "compute_reward", None)):
            why = "its unwrapped env has no compute_reward"
        if why is not None:
            env.close()
            raise ValueError(f"{env_id!r} is not a goal env: {why}")
        self._env = env
        index_robot_lookups(u)  # same observations, without a name search per joint per step
        self._compute = u.compute_reward
        if hasattr(u, "ignore_z_target_rotation") and getattr(u, "reward_type", "") == "sparse":
            self._compute = partial(_hand_manipulate_reward, u)
        self.observation_dim = int(np.prod(space["observation"].shape))
        self.goal_dim = int(np.prod(space["desired_goal"].shape))
        self.action_dim, self.max_u = action_bound(env.action_space, self.name)
        obs, _ = env.reset(seed=seed)
        self._offset = self._probe_offset(obs)
        self._t = 0
        self._last: StepResult | None = None

    def _probe_offset(self, obs: Obs) -> float:
        g = np.asarray(obs["desired_goal"], dtype=np.float64)
        ag0 = np.asarray(obs["achieved_goal"], dtype=np.float64)
        # compute_reward(x, x) over x = g, -g, ag, -ag: the best is the reward of a success.
        # One x is not enough: HandManipulate's own reward fails about 8% of goals against
        # themselves (its Euler round trip flips the quaternion's sign), never both of g, -g.
        same = np.stack([g, -g, ag0, -ag0])
        r_success = float(np.max(np.asarray(self._compute(same, same.copy(), {}))))
        if r_success not in (0.0, 1.0):
            raise ValueError(f"{self.name}: compute_reward(g, g) = {r_success}, expected a sparse "
                             "0/-1 or 1/0 reward (dense rewards are not supported)")
        offset = -r_success
        others = np.stack([g + 1e3, -g, ag0, g + 10.0, g + 1.0, g + 0.1, g + 0.01])
        r = np.asarray(self._compute(others, np.broadcast_to(g, others.shape).copy(), {}))
        if not np.all((r + offset == 0.0) | (r + offset == -1.0)):
            raise ValueError(f"{self.name}: compute_reward is not a sparse 0/-1 or 1/0 reward "
                             f"(probe gave {r.tolist()}); dense rewards are not supported")
        return offset

    def reset(self, seed: int | None = None) -> Obs:
        obs, _ = self._env.reset(seed=pop_seed(self, seed))
        self._t = 0
        self._last = None
        return obs

    def step(self, action: np.ndarray) -> StepResult:
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        if self._last is not None:  # the wrapped env terminated: absorbing last state
            obs, reward, _, _, info = self._last
            return {k: v.copy() for k, v in obs.items()}, reward, True, truncated, dict(info)
        obs, raw_reward, terminated, _, info = self._env.step(action)
        reward = float(raw_reward) + self._offset
        success = info.get("is_success", info.get("success"))
        info["is_success"] = float(reward == 0.0) if success is None else float(success)
        if terminated:
            self._last = (obs, reward, True, False, info)
        return obs, reward, bool(terminated), truncated, info

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        r = np.asarray(self._compute(achieved_goal, desired_goal, {}), dtype=np.float32)
        return r + np.float32(self._offset) if self._offset else r

    def close(self) -> None:
        self._env.close()


@cache
def register_robotics() -> None:
    # Its import prints a notice about the Adroit envs (not used here) to stderr on every start.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
