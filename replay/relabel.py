"""Vectorized hindsight relabeling with the 'future' strategy (Andrychowicz et al. 2017).

A transition (episode e, step t) is drawn uniformly from B_o; with probability
1 - 1/(1 + replay_k) its goal is replaced by the achieved goal of a later step t' in (t, T] of the
same episode, and its reward is recomputed by the environment's pure `compute_reward`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bher.common.types import Transitions
from bher.replay.episodes import EpisodeBuffer

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def future_p(replay_k: int) -> float:
    return 1.0 - 1.0 / (1.0 + replay_k)


def sample_future(buf: EpisodeBuffer, n: int, replay_k: int, reward_fn: RewardFn,
                  rng: np.random.Generator, relabel_all: bool = False,
                  episode_p: np.ndarray | None = None) -> Transitions:
    """Sample `n` transitions from `buf`, relabeling a future_p share (all if `relabel_all`);
    episodes uniformly, or by `episode_p` (one probability per stored episode)."""
    return sample_future_indexed(buf, n, replay_k, reward_fn, rng, relabel_all, episode_p)[0]


def sample_future_indexed(buf: EpisodeBuffer, n: int, replay_k: int, reward_fn: RewardFn,
                          rng: np.random.Generator, relabel_all: bool = False,
                          episode_p: np.ndarray | None = None,
                          ) -> tuple[Transitions, np.ndarray, np.ndarray]:
    """`sample_future`, also returning each transition's episode slot and step."""
    if buf.size == 0:
        raise ValueError("cannot sample from an empty original buffer")
    t_max = buf.horizon
    if episode_p is None:
        ep = rng.integers(0, buf.size, size=n)
    else:
        ep = rng.choice(buf.size, size=n, p=episode_p)
    t = rng.integers(0, t_max, size=n)
    p = 1.0 if relabel_all else future_p(replay_k)
    relabeled = rng.random(n) < p
    # t' uniform in {t+1, ..., T}: achieved goal after the step, up to the episode's last.
    future_t = t + 1 + (rng.random(n) * (t_max - t)).astype(np.int64)
    g = buf.g[ep, t].copy()
    g[relabeled] = buf.ag[ep[relabeled], future_t[relabeled]]
    ag_next = buf.ag[ep, t + 1]
    r = np.asarray(reward_fn(ag_next, g), np.float32).reshape(n)
    tr = Transitions(o=buf.o[ep, t], g=g, u=buf.u[ep, t], r=r, o2=buf.o[ep, t + 1],
                     relabeled=relabeled)
    return tr, ep, t


def episode_goals_for_normalizer(o: np.ndarray, ag: np.ndarray, g: np.ndarray, replay_k: int,
                                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Observations and relabeled goals of a fresh episode batch, as the normalizer should see them
    (baselines updates the goal statistics with hindsight goals, not only desired ones)."""
    e, t_max = g.shape[0], g.shape[1]
    n = e * t_max
    ep = rng.integers(0, e, size=n)
    t = rng.integers(0, t_max, size=n)
    future_t = t + 1 + (rng.random(n) * (t_max - t)).astype(np.int64)
    goals = g[ep, t].copy()
    mask = rng.random(n) < future_p(replay_k)
    goals[mask] = ag[ep[mask], future_t[mask]]
    return o[ep, t], goals
