"""Lock-step rounds (`--sync`): a round's inserts held until every row of the run is in, then
stored as one block in head order, as `bher train` stores them.

Algorithm 2 stores a cycle's K episodes at once, in head order; the normalizer's update and the
relabeling draws that follow depend on that order (and floating-point sums on the grouping). On
the bus each actor inserts its own heads' episodes when they are done, in whatever order the
actors finish. Under `--sync` the replay holds each insert here until the round is complete (a
cycle's policy episodes, or one round of the random warm-up: every head's rows exactly once)
and then stores the round in head order. Pure algorithm: no bus.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from collections.abc import Sequence
from typing import Generic, NamedTuple, TypeVar

import numpy as np

from bher.common.types import Episodes

log = logging.getLogger("bher.replay")

T = TypeVar("T")  # what the caller keeps with each insert (e.g. its request)


class Staged(NamedTuple, Generic[T]):
    heads: tuple[int, ...]  # the head of each episode
    episodes: Episodes
    item: T


class Round(NamedTuple, Generic[T]):
    warmup: bool
    episodes: Episodes  # every row of the run, in head order
    items: list[T]  # the inserts it was made of, in head order


def concat(parts: Sequence[Episodes]) -> Episodes:
    if len(parts) == 1:
        return parts[0]
    return Episodes(*(np.concatenate(arrays) for arrays in zip(*parts, strict=True)))


class RoundStage(Generic[T]):
    """Inserts of each kind (policy, warm-up) queued per head set, oldest first. A round is
    complete when the oldest insert of some head sets together hold the run's layout (every
    head `per_head` times); it is then taken out whole, sorted by head."""

    def __init__(self, layout: Sequence[int]) -> None:
        self.layout = Counter(int(h) for h in layout)
        self.size = len(layout)
        self._queues: dict[tuple[bool, tuple[int, ...]], deque[Staged[T]]] = {}

    def __len__(self) -> int:
        """Episodes held."""
        return sum(s.episodes.n_episodes for q in self._queues.values() for s in q)

    def add(self, heads: Sequence[int], episodes: Episodes, warmup: bool, item: T) -> None:
        key = (warmup, tuple(int(h) for h in heads))
        self._queues.setdefault(key, deque()).append(Staged(key[1], episodes, item))

    def items(self) -> list[T]:
        """Everything held, oldest first within each head set (for a checkpoint)."""
        return [s.item for q in self._queues.values() for s in q]

    def pop_round(self) -> Round[T] | None:
        """The oldest complete round, if any (warm-up rounds first: they come first)."""
        for warmup in (True, False):
            fronts = [(key, q[0]) for key, q in self._queues.items() if key[0] == warmup and q]
            if not fronts:
                continue
            have = Counter(h for _, s in fronts for h in s.heads)
            held = sum(s.episodes.n_episodes for key, q in self._queues.items()
                       if key[0] == warmup for s in q)
            if have == self.layout:
                chosen = sorted(fronts, key=lambda f: f[1].heads)
            elif held >= 2 * self.size:  # the inserts do not partition the heads
                log.warning("%s inserts of %d episodes do not make up whole rounds of the run's "
                            "heads (two actors playing one head?): storing them in arrival "
                            "order, no longer exactly Algorithm 2", "warm-up" if warmup
                            else "policy", held)
                chosen = fronts
            else:
                continue
            for key, _ in chosen:
                self._queues[key].popleft()
                if not self._queues[key]:
                    del self._queues[key]
            parts = [s for _, s in chosen]
            return Round(warmup, concat([s.episodes for s in parts]), [s.item for s in parts])
        return None
