"""Vectorized hindsight relabeling (Andrychowicz et al. 2017).

A transition (episode e, step t) is drawn from B_o; with probability `share` (1 - 1/(1 + replay_k)
for HER's ratio, 1 for the paper's 'BHER w/o original data') its goal is replaced by an achieved
goal of the same episode, and its reward is recomputed by the environment's pure
`compute_reward`. Which achieved goal is the goal-selection strategy, picked once
(`Relabeler.of`):

- future: the achieved goal after a uniform step t' in {t+1, ..., T} (the paper's, and HER's best)
- final: the episode's last achieved goal (t' = T)
- episode: the achieved goal after a uniform step t' in {1, ..., T} of the episode
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bher.common.envs.registry import RewardFn
from bher.common.types import Transitions
from bher.replay.episodes import EpisodeBuffer

StepFn = Callable[[np.ndarray, int, np.random.Generator], np.ndarray]
"""(steps t [n], horizon T, rng) -> the step t' whose achieved goal becomes the new goal."""


def future_p(replay_k: int) -> float:
    return 1.0 - 1.0 / (1.0 + replay_k)


def future_steps(t: np.ndarray, t_max: int, rng: np.random.Generator) -> np.ndarray:
    return t + 1 + (rng.random(t.shape[0]) * (t_max - t)).astype(np.int64)


def final_steps(t: np.ndarray, t_max: int, rng: np.random.Generator) -> np.ndarray:
    return np.full(t.shape[0], t_max, np.int64)


def episode_steps(t: np.ndarray, t_max: int, rng: np.random.Generator) -> np.ndarray:
    return 1 + (rng.random(t.shape[0]) * t_max).astype(np.int64)


GOAL_SELECTIONS: dict[str, StepFn] = {
    "future": future_steps, "final": final_steps, "episode": episode_steps}


@dataclass(frozen=True)
class Relabeler:
    """Which share of drawn transitions gets a hindsight goal, and which goal it gets."""

    share: float
    steps: StepFn
    reward_fn: RewardFn

    @classmethod
    def of(cls, strategy: str, replay_k: int, reward_fn: RewardFn,
           relabel_all: bool = False) -> Relabeler:
        if strategy not in GOAL_SELECTIONS:
            raise ValueError(f"unknown goal selection {strategy!r}; known: "
                             f"{', '.join(GOAL_SELECTIONS)}")
        return cls(1.0 if relabel_all else future_p(replay_k), GOAL_SELECTIONS[strategy],
                   reward_fn)

    def transitions(self, buf: EpisodeBuffer, ep: np.ndarray, t: np.ndarray,
                    rng: np.random.Generator) -> Transitions:
        """The transitions at (episode slot `ep`, step `t`), a `share` of them relabeled."""
        n = ep.shape[0]
        relabeled = rng.random(n) < self.share
        new_t = self.steps(t, buf.horizon, rng)
        g = buf.g[ep, t].copy()
        g[relabeled] = buf.ag[ep[relabeled], new_t[relabeled]]
        ag_next = buf.ag[ep, t + 1]
        r = np.asarray(self.reward_fn(ag_next, g), np.float32).reshape(n)
        return Transitions(o=buf.o[ep, t], g=g, u=buf.u[ep, t], r=r, o2=buf.o[ep, t + 1],
                           relabeled=relabeled)


def episode_goals_for_normalizer(o: np.ndarray, ag: np.ndarray, g: np.ndarray, replay_k: int,
                                 rng: np.random.Generator, steps: StepFn = future_steps,
                                 ) -> tuple[np.ndarray, np.ndarray]:
    """Observations and relabeled goals of a fresh episode batch, as the normalizer should see them
    (baselines updates the goal statistics with hindsight goals, not only desired ones), at
    HER's ratio whatever share the minibatches relabel."""
    e, t_max = g.shape[0], g.shape[1]
    n = e * t_max
    ep = rng.integers(0, e, size=n)
    t = rng.integers(0, t_max, size=n)
    new_t = steps(t, t_max, rng)
    goals = g[ep, t].copy()
    mask = rng.random(n) < future_p(replay_k)
    goals[mask] = ag[ep[mask], new_t[mask]]
    return o[ep, t], goals
