"""Rollouts: n environments stepped in lock-step, row i played by head heads[i].

The policy is evaluated once per step for all rows (one batched forward over the heads), so a
process hosting several heads pays one inference per step, not one per head.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bher.common.envs.base import GoalEnv
from bher.common.nets.policy import Policy
from bher.common.rundir import derived_seed
from bher.common.types import Episodes


class RolloutWorker:
    def __init__(self, envs: Sequence[GoalEnv], policy: Policy, heads: Sequence[int],
                 seed: int) -> None:
        if len(envs) != len(heads):
            raise ValueError(f"{len(envs)} environments for {len(heads)} heads")
        self.envs = list(envs)
        self.policy = policy
        self.heads = np.asarray(heads, np.int64)
        self.horizon = envs[0].max_episode_steps
        self.rng = np.random.default_rng(seed)
        self._seeds: list[int | None] = [derived_seed(seed, "env", i) for i in range(len(envs))]
        self.steps = 0  # environment steps taken

    def _reset(self) -> list[dict[str, np.ndarray]]:
        obs = [env.reset(seed=s) for env, s in zip(self.envs, self._seeds, strict=True)]
        self._seeds = [None] * len(self.envs)  # seed once; later resets continue the env's RNG
        return obs

    def generate(self, explore: bool, random_actions: bool = False) -> Episodes:
        """One episode per environment: [n, T(+1), ...]; with `random_actions`, uniformly
        random actions instead of the policy's (the authors' random_init episodes)."""
        n, t_max = len(self.envs), self.horizon
        first = self._reset()
        od, gd = first[0]["observation"].shape[0], first[0]["desired_goal"].shape[0]
        ad = self.policy.spec.act_dim
        o = np.empty((n, t_max + 1, od), np.float32)
        ag = np.empty((n, t_max + 1, gd), np.float32)
        g = np.empty((n, t_max, gd), np.float32)
        u = np.empty((n, t_max, ad), np.float32)
        success = np.zeros(n, np.float32)
        for i, ob in enumerate(first):
            o[i, 0], ag[i, 0] = ob["observation"], ob["achieved_goal"]
            g[i, :] = ob["desired_goal"]
        for t in range(t_max):
            if random_actions:
                u[:, t] = self.rng.uniform(-self.policy.spec.max_u, self.policy.spec.max_u,
                                           (n, ad))
            else:
                u[:, t] = self.policy.act(o[:, t], g[:, t], self.heads, explore, self.rng)
            for i, env in enumerate(self.envs):
                ob, _, _, _, info = env.step(u[i, t])
                o[i, t + 1], ag[i, t + 1] = ob["observation"], ob["achieved_goal"]
                if t == t_max - 1:
                    success[i] = float(info["is_success"])
        self.steps += n * t_max
        return Episodes(o=o, ag=ag, g=g, u=u, success=success)

    def evaluate(self, rollouts: int) -> float:
        """Noise-free success rate at the last step, over `rollouts` episodes of every row."""
        return float(np.mean([self.generate(explore=False).success for _ in range(rollouts)]))

    def close(self) -> None:
        for env in self.envs:
            env.close()
