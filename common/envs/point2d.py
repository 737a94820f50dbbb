"""Point2DLargeEnv: multiworld's 2-d point reaching task, re-implemented in numpy."""

from __future__ import annotations

import numpy as np

from bher.common.envs.base import (
    DEFAULT_T,
    Obs,
    StepResult,
    pop_seed,
    sparse_reward,
)


class Point2DLargeEnv:
    """multiworld's Point2DLargeEnv in numpy: a point in the arena [-4, 4]^2.

    Reset samples position and goal uniformly in the arena; a step clips the action to
    [-1, 1]^2, adds it to the position and clips the position to the arena. Observation and
    achieved goal are the position, desired goal the goal; success is distance < 1.
    """

    name = "Point2DLargeEnv"
    observation_dim = 2
    goal_dim = 2
    action_dim = 2
    max_u = 1.0
    BOUNDARY = 4.0
    TARGET_RADIUS = 1.0

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._rng = np.random.default_rng(seed)
        self._pos = np.zeros(2)
        self._goal = np.zeros(2)
        self._t = 0

    def reset(self, seed: int | None = None) -> Obs:
        seed = pop_seed(self, seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._pos = self._rng.uniform(-self.BOUNDARY, self.BOUNDARY, size=2)
        self._goal = self._rng.uniform(-self.BOUNDARY, self.BOUNDARY, size=2)
        self._t = 0
        return self._obs()

    def _obs(self) -> Obs:
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(),
                "desired_goal": self._goal.copy()}

    def step(self, action: np.ndarray) -> StepResult:
        u = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._pos = np.clip(self._pos + u, -self.BOUNDARY, self.BOUNDARY)
        self._t += 1
        reward = float(self.compute_reward(self._pos, self._goal))
        truncated = self._t >= self.max_episode_steps
        return self._obs(), reward, False, truncated, {"is_success": reward + 1.0}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return sparse_reward(achieved_goal, desired_goal, self.TARGET_RADIUS, inclusive=False)

    def close(self) -> None:
        pass
