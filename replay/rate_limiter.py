"""Samples-per-insert rate limiting in units of the paper's cycle (as Reverb's
SampleToInsertRatio, but counted in cycles).

One cycle of Algorithm 2 is `cycle_episodes` = K inserted episodes followed by `cycle_samples` =
n_batches sampled minibatches (one per head each). With `tolerance` = 0 (`--sync`) the two sides
move in lock-step: the learner may only sample a cycle's minibatches once all of that cycle's
episodes are in, and actors may only insert the next cycle's episodes once the learner has
drawn the current cycle's. With `tolerance` = x > 0 either side may run up to x cycles ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class RateLimiter:
    cycle_episodes: int
    cycle_samples: int
    tolerance: float = 0.0
    inserted: int = 0  # episodes
    sampled: int = 0  # minibatch requests (each: one minibatch per head)

    def __post_init__(self) -> None:
        if self.cycle_episodes < 1 or self.cycle_samples < 1:
            raise ValueError("a cycle needs at least one episode and one sample")
        if self.tolerance < 0:
            raise ValueError("rate tolerance must be >= 0")

    def insert_limit(self) -> float:
        """Episodes that may have been inserted, given the samples drawn so far."""
        done_cycles = self.sampled // self.cycle_samples if self.tolerance == 0 else (
            self.sampled / self.cycle_samples)
        return self.cycle_episodes * (done_cycles + 1 + self.tolerance)

    def sample_limit(self) -> float:
        """Minibatches that may have been drawn, given the episodes inserted so far."""
        if self.inserted < self.cycle_episodes:
            return 0  # nothing until one whole cycle of data is in
        if self.tolerance == 0:
            return self.cycle_samples * (self.inserted // self.cycle_episodes)
        return self.cycle_samples * (self.inserted / self.cycle_episodes + self.tolerance)

    def can_insert(self, episodes: int) -> bool:
        # One insert never needs more room than a cycle, so this never deadlocks while
        # episodes <= cycle_episodes.
        return self.inserted + episodes <= math.floor(self.insert_limit() + 1e-9)

    def can_sample(self) -> bool:
        return self.sampled + 1 <= math.floor(self.sample_limit() + 1e-9)

    def insert(self, episodes: int) -> None:
        self.inserted += episodes

    def sample(self) -> None:
        self.sampled += 1

    def state_dict(self) -> dict[str, int]:
        return {"inserted": self.inserted, "sampled": self.sampled}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.inserted, self.sampled = int(state["inserted"]), int(state["sampled"])
