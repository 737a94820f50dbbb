"""Rollouts: n environments stepped in lock-step, row i played by head heads[i].

The policy is evaluated once per step for all rows (one batched forward over the heads), so a
process hosting several heads pays one inference per step, not one per head. The
environments step here or in worker processes (`bher.common.envs.batch`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bher.common.envs.base import GoalEnv
from bher.common.envs.batch import EnvBatch, LocalEnvs
from bher.common.nets.policy import Policy
from bher.common.rundir import derived_seed
from bher.common.types import Episodes


class RolloutWorker:
    def __init__(self, envs: Sequence[GoalEnv] | EnvBatch, policy: Policy, heads: Sequence[int],
                 seed: int) -> None:
        self.envs: EnvBatch = LocalEnvs(envs) if isinstance(envs, Sequence) else envs
        if self.envs.size != len(heads):
            raise ValueError(f"{self.envs.size} environments for {len(heads)} heads")
        self.policy = policy
        self.heads = np.asarray(heads, np.int64)
        self.horizon = self.envs.max_episode_steps
        self.rng = np.random.default_rng(seed)
        self._seeds: list[int | None] = [derived_seed(seed, "env", i) for i in range(len(heads))]
        self.steps = 0  # environment steps taken

    @property
    def rows(self) -> int:
        return self.envs.size

    def generate(self, explore: bool, random_actions: bool = False) -> Episodes:
        """One episode per environment: [n, T(+1), ...]; with `random_actions`, uniformly
        random actions instead of the policy's (the authors' random_init episodes)."""
        n, t_max, spec = self.rows, self.horizon, self.policy.spec
        o = np.empty((n, t_max + 1, spec.obs_dim), np.float32)
        ag = np.empty((n, t_max + 1, spec.goal_dim), np.float32)
        g = np.empty((n, t_max, spec.goal_dim), np.float32)
        u = np.empty((n, t_max, spec.act_dim), np.float32)
        success = np.zeros(n, np.float32)
        self.envs.reset_all(self._seeds, o[:, 0], ag[:, 0], g[:, 0])
        self._seeds = [None] * n  # seed once; later resets continue the env's RNG
        g[:, 1:] = g[:, :1]
        for t in range(t_max):
            if random_actions:
                u[:, t] = self.rng.uniform(-spec.max_u, spec.max_u, (n, spec.act_dim))
            else:
                u[:, t] = self.policy.act(o[:, t], g[:, t], self.heads, explore, self.rng)
            self.envs.step_all(u[:, t], o[:, t + 1], ag[:, t + 1], success)
        self.steps += n * t_max
        return Episodes(o=o, ag=ag, g=g, u=u, success=success)

    def evaluate(self, rollouts: int) -> float:
        """Noise-free success rate at the last step, over `rollouts` episodes of every row."""
        return float(np.mean([self.generate(explore=False).success for _ in range(rollouts)]))

    def close(self) -> None:
        self.envs.close()
