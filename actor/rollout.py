"""Rollouts: n environments stepped in lock-step, row i played by head heads[i].

The policy is evaluated once per step for all rows (one batched forward over the heads), so a
process hosting several heads pays one inference per step, not one per head. The
environments step here or in worker processes (`bher.common.envs.batch`).

Every row draws from streams of its own, named by its role, head and replica
(`bher.common.streams.seed_sequence`): its env's reset seed, its exploration noise, its
warm-up actions. With the rows' slots in the run's full layout (`RowSlots`), a head's episodes
are the same bits whichever process plays it and whichever heads share that process.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import numpy as np

from bher.common.envs.base import GoalEnv
from bher.common.envs.batch import EnvBatch, LocalEnvs
from bher.common.nets.policy import Policy, RowSlots
from bher.common.streams import generator, stream_int
from bher.common.types import Episodes

Role = Literal["explore", "evaluate"]


def replicas(heads: Sequence[int]) -> list[int]:
    """Each row's replica index among the rows of its head: [0, 0, 1] for heads [3, 5, 5]."""
    seen: dict[int, int] = {}
    out = []
    for h in heads:
        out.append(seen.get(int(h), 0))
        seen[int(h)] = out[-1] + 1
    return out


class Rollouts:
    """A policy playing whole episodes on n environments at once, row i by head heads[i]:
    training episodes (`generate`), warm-up episodes (`warmup`) and evaluations (`evaluate`).
    It runs in its caller's thread; the environments may step in worker processes."""

    def __init__(self, envs: Sequence[GoalEnv] | EnvBatch, policy: Policy, heads: Sequence[int],
                 seed: int, role: Role = "explore", slots: RowSlots | None = None) -> None:
        """`heads`: the head of each row; `seed`: the run's seed, from which each row's
        streams are derived; `slots`: the rows' places in the run's full layout (default:
        these rows are all of it)."""
        self.envs: EnvBatch = LocalEnvs(envs) if isinstance(envs, Sequence) else envs
        if self.envs.size != len(heads):
            raise ValueError(f"{self.envs.size} environments for {len(heads)} heads")
        self.policy = policy
        self.heads = np.asarray(heads, np.int64)
        self.slots = slots or RowSlots.identity(len(heads))
        self.horizon = self.envs.max_episode_steps
        keys = [("row", role, int(h), r) for h, r in zip(heads, replicas(heads), strict=True)]
        self.noise = [generator(seed, *k, "noise") for k in keys]
        self.warmup_rngs = [generator(seed, *k, "warmup") for k in keys]
        self._seeds: list[int | None] = [stream_int(seed, *k, "env") for k in keys]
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
                for i, rng in enumerate(self.warmup_rngs):
                    u[i, t] = rng.uniform(-spec.max_u, spec.max_u, spec.act_dim)
            else:
                u[:, t] = self.policy.act(o[:, t], g[:, t], self.heads, explore, self.noise,
                                          self.slots)
            self.envs.step_all(u[:, t], o[:, t + 1], ag[:, t + 1], success)
        self.steps += n * t_max
        return Episodes(o=o, ag=ag, g=g, u=u, success=success)

    def warmup(self, rounds: int) -> Iterator[Episodes]:
        """The authors' random_init: `rounds` episodes of every row with uniformly random
        actions, one round at a time (the caller stores each before the next is played)."""
        for _ in range(rounds):
            yield self.generate(explore=True, random_actions=True)

    def evaluate(self, rollouts: int, between: Callable[[], None] = lambda: None) -> float:
        """Noise-free success rate at the last step, over `rollouts` episodes of every row;
        `between()` runs after each (the evaluator's stops there when asked to)."""
        success = []
        for _ in range(rollouts):
            success.append(self.generate(explore=False).success)
            between()
        return float(np.mean(success))

    def close(self) -> None:
        self.envs.close()
