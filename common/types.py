"""Typed containers that flow between actors, the replay and the learner."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Episodes(NamedTuple):
    """A batch of E whole episodes of T steps (observations and achieved goals have T + 1)."""

    o: np.ndarray  # [E, T+1, obs_dim] float32
    ag: np.ndarray  # [E, T+1, goal_dim] float32
    g: np.ndarray  # [E, T, goal_dim] float32
    u: np.ndarray  # [E, T, act_dim] float32
    success: np.ndarray  # [E] float32, is_success at the last step

    @property
    def n_episodes(self) -> int:
        return int(self.u.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.u.shape[1])


class Transitions(NamedTuple):
    """Transitions, leading dims [...] (e.g. [N] from B_o or [K, B] for one minibatch per head)."""

    o: np.ndarray  # [..., obs_dim]
    g: np.ndarray  # [..., goal_dim]
    u: np.ndarray  # [..., act_dim]
    r: np.ndarray  # [...]
    o2: np.ndarray  # [..., obs_dim]
    relabeled: np.ndarray  # [...] bool: the goal was replaced by a future achieved goal


class Batch(NamedTuple):
    """One minibatch per head: transitions [K, B, ...] with their loss weights [K, B]."""

    transitions: Transitions
    weights: np.ndarray  # [K, B] float32


class EnvSpec(NamedTuple):
    """What the networks and buffers need to know of an environment."""

    obs_dim: int
    goal_dim: int
    act_dim: int
    max_u: float
    horizon: int
