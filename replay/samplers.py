"""The parts a variant is made of, each picked once when the replay is built (`build_samplers`):

- an episode sampler: which of B_o's episodes a transition is drawn from (uniform, or energy:
  HEREBP, Zhao & Tresp 2018);
- a relabeler (bher.replay.relabel): which share gets a hindsight goal, and which goal;
- a minibatch source: B_h by a transition priority (bher.replay.priority: eq. 2 or its
  ablations), or CHER's curriculum selection from relabeled candidates of B_o (Fang et al.
  2019).

`ReplayCore` holds one of each and branches on none.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from bher.common.config.settings import ReplayConfig
from bher.common.types import Batch, Episodes, Transitions
from bher.replay import cher
from bher.replay.energy import episode_probs, trajectory_energy
from bher.replay.episodes import EpisodeBuffer
from bher.replay.her_buffer import HERBuffer
from bher.replay.priority import TransitionPriority, make_priority
from bher.replay.relabel import Relabeler


class EpisodeSampler(Protocol):
    def stored(self, slots: np.ndarray, episodes: Episodes) -> None:
        """`episodes` went into B_o at `slots`."""
        ...

    def draw(self, size: int, n: int, rng: np.random.Generator) -> np.ndarray:
        """`n` episode slots among B_o's first `size`."""
        ...

    def state_dict(self, size: int) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any], size: int) -> None: ...


class UniformEpisodes:
    def stored(self, slots: np.ndarray, episodes: Episodes) -> None:
        pass

    def draw(self, size: int, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.integers(0, size, size=n)

    def state_dict(self, size: int) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any], size: int) -> None:
        pass


class EnergyEpisodes:
    """HEREBP: episodes drawn in proportion to their achieved goals' trajectory energy."""

    def __init__(self, capacity: int, layout: str, dt: float, clip: float) -> None:
        self.energy = np.zeros(capacity)  # per B_o slot
        self.layout, self.dt, self.clip = layout, dt, clip

    def stored(self, slots: np.ndarray, episodes: Episodes) -> None:
        self.energy[slots] = trajectory_energy(episodes.ag, self.layout, self.dt, self.clip)

    def draw(self, size: int, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.choice(size, size=n, p=episode_probs(self.energy[:size]))

    def state_dict(self, size: int) -> dict[str, Any]:
        return {"energy": self.energy[:size]}

    def load_state_dict(self, state: dict[str, Any], size: int) -> None:
        energy = np.asarray(state["energy"])
        if energy.shape != (size,):
            raise ValueError(f"checkpoint holds {energy.shape} episode energies, B_o {size} "
                             "episodes")
        self.energy[:size] = energy


def draw_transitions(buf: EpisodeBuffer, n: int, episodes: EpisodeSampler,
                     relabeler: Relabeler, rng: np.random.Generator,
                     ) -> tuple[Transitions, np.ndarray, np.ndarray]:
    """`n` transitions of B_o, relabeled; with each one's episode slot and step."""
    if buf.size == 0:
        raise ValueError("cannot sample from an empty original buffer")
    ep = episodes.draw(buf.size, n, rng)
    t = rng.integers(0, buf.horizon, size=n)
    return relabeler.transitions(buf, ep, t, rng), ep, t


class MinibatchSource(Protocol):
    def sample(self, heads: int, batch_size: int, rng: np.random.Generator) -> Batch:
        """One minibatch per head: [K, B, ...]."""
        ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


@dataclass
class PriorityMinibatches:
    """Minibatches from B_h, each head's drawn by `priority` (paper Algorithm 1, line 10)."""

    her: HERBuffer
    priority: TransitionPriority
    weighted: bool

    def sample(self, heads: int, batch_size: int, rng: np.random.Generator) -> Batch:
        return self.her.sample(heads, batch_size, self.priority, rng, weighted=self.weighted)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


@dataclass
class CherMinibatches:
    """CHER: each head's minibatch chosen greedily from `candidates` times as many relabeled
    transitions of B_o, the proximity weight growing with the minibatches drawn."""

    original: EpisodeBuffer
    episodes: EpisodeSampler
    relabeler: Relabeler
    candidates: int
    lambda0: float
    growth: float
    n_batches: int
    drawn: int = 0  # minibatches drawn so far: the curriculum's clock

    def sample(self, heads: int, batch_size: int, rng: np.random.Generator) -> Batch:
        self.drawn += 1
        lam = self.lambda0 * (1.0 + self.growth) ** (self.drawn / self.n_batches)
        parts = []
        for _ in range(heads):
            tr, ep, t = draw_transitions(self.original, self.candidates * batch_size,
                                         self.episodes, self.relabeler, rng)
            idx = cher.select(tr.g, self.original.g[ep, t], batch_size, lam)
            parts.append(Transitions(*(a[idx] for a in tr)))
        stacked = Transitions(*(np.stack(arrays) for arrays in zip(*parts, strict=True)))
        return Batch(stacked, np.ones((heads, batch_size), np.float32))

    def state_dict(self) -> dict[str, Any]:
        return {"drawn": self.drawn}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.drawn = int(state["drawn"])


@dataclass(frozen=True)
class Samplers:
    episodes: EpisodeSampler
    relabeler: Relabeler
    minibatches: MinibatchSource


def build_samplers(rc: ReplayConfig, original: EpisodeBuffer, her: HERBuffer,
                   relabeler: Relabeler, goal_layout: str, n_batches: int) -> Samplers:
    """The parts `rc` names (a variant's settings)."""
    episodes: EpisodeSampler = (
        EnergyEpisodes(original.capacity, goal_layout, rc.energy_dt, rc.energy_clip)
        if rc.episode_priority == "energy" else UniformEpisodes())
    minibatches: MinibatchSource
    if rc.minibatch == "cher":
        minibatches = CherMinibatches(original, episodes, relabeler, rc.cher_candidates,
                                      rc.cher_lambda0, rc.cher_lambda_growth, n_batches)
    else:
        minibatches = PriorityMinibatches(
            her, make_priority(rc.priority, rc.temperature, rc.priority_eps),
            rc.weight_by_priority)
    return Samplers(episodes, relabeler, minibatches)
