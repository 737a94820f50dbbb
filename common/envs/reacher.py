"""Reacher: gymnasium's MuJoCo Reacher-v5 with the BHER authors' goal wrapper (8-d observation)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from bher.common.envs.base import (
    DEFAULT_T,
    Obs,
    StepResult,
    action_bound,
    pop_seed,
    sparse_reward,
)


class ReacherGoalEnv:
    """gymnasium MuJoCo Reacher-v5 as a goal env.

    The BHER authors' goal wrapper: achieved_goal = fingertip xy, desired_goal = target xy (body
    positions, as Reacher's own distance reward uses them); the 8-d observation is cos/sin of
    the two joint angles and the two joint velocities (`raw[[0, 1, 2, 3, 6, 7]]`, Reacher's
    observation without the target and fingertip-minus-target, so the goal is not leaked) plus
    the fingertip xy. Success: distance <= 0.02 (reward -1 only where distance > 0.02).
    """

    name = "Reacher"
    goal_dim = 2
    observation_dim = 8
    THRESHOLD = 0.02
    _OBS_INDEX = np.array([0, 1, 2, 3, 6, 7])

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._env = gym.make("Reacher-v5", max_episode_steps=max_episode_steps,
                             disable_env_checker=True)
        self._mj: Any = self._env.unwrapped
        self.action_dim, self.max_u = action_bound(self._env.action_space, self.name)
        self._goal = np.zeros(2)
        self._t = 0

    def _obs(self, raw: np.ndarray) -> Obs:
        tip = self._mj.get_body_com("fingertip")[:2].copy()
        return {"observation": np.concatenate([raw[self._OBS_INDEX], tip]),
                "achieved_goal": tip, "desired_goal": self._goal.copy()}

    def reset(self, seed: int | None = None) -> Obs:
        raw, _ = self._env.reset(seed=pop_seed(self, seed))
        self._goal = self._mj.get_body_com("target")[:2].copy()
        self._t = 0
        return self._obs(raw)

    def step(self, action: np.ndarray) -> StepResult:
        raw, _, terminated, _, _ = self._env.step(action)
        self._t += 1
        obs = self._obs(raw)
        reward = float(self.compute_reward(obs["achieved_goal"], self._goal))
        truncated = self._t >= self.max_episode_steps
        return obs, reward, bool(terminated), truncated, {"is_success": reward + 1.0}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return sparse_reward(achieved_goal, desired_goal, self.THRESHOLD, inclusive=True)

    def close(self) -> None:
        self._env.close()
