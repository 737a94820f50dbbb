"""The HER buffer B_h: a small FIFO of relabeled transitions, each with its Q variance."""

from __future__ import annotations

from typing import Any

import numpy as np

from bher.common.types import Batch, Transitions
from bher.replay.priority import TransitionPriority, cumulative, loss_weights, sample_indices


class HERBuffer:
    def __init__(self, capacity: int, obs_dim: int, goal_dim: int, act_dim: int) -> None:
        self.capacity = capacity
        self.o = np.zeros((capacity, obs_dim), np.float32)
        self.g = np.zeros((capacity, goal_dim), np.float32)
        self.u = np.zeros((capacity, act_dim), np.float32)
        self.r = np.zeros(capacity, np.float32)
        self.o2 = np.zeros((capacity, obs_dim), np.float32)
        self.relabeled = np.zeros(capacity, bool)
        self.variance = np.zeros(capacity, np.float64)
        self.size = 0
        self.next = 0
        # B_h changes once per cycle and is sampled n_batches times in between: what is
        # derived from its contents (the probabilities and their CDF, 2/3 of a draw's time;
        # the per-origin means) is kept here until the next change (`changed`).
        self._derived: dict[tuple, Any] = {}
        # a state_dict hands out views of the arrays (a checkpoint's writer reads them beside
        # the serve thread): the next write in place copies them first (copy-on-write)
        self._shared = False

    def push(self, tr: Transitions, variance: np.ndarray) -> None:
        """Append transitions with their variances, dropping the oldest when full. A push of
        exactly B_h's capacity at slot 0 keeps `tr`'s arrays themselves as B_h's storage: the
        caller hands them over and must not change them (the refill's are fresh)."""
        n = tr.r.shape[0]
        variance = np.asarray(variance, np.float64).reshape(-1)
        if variance.shape != (n,) or not np.all(np.isfinite(variance)) or np.any(variance < 0):
            raise ValueError("variances must be finite, non-negative, one per transition")
        whole = n == self.capacity  # not a slice of a bigger push: B_h would keep all of it
        if n > self.capacity:  # only the newest fit
            tr = Transitions(*(a[-self.capacity:] for a in tr))
            variance, n = variance[-self.capacity:], self.capacity
        if whole and self.next == 0 and self._adoptable(tr):
            # The authors' setting refills all of B_h every cycle: take the arrays as they
            # are, in the slots a copy would put them in (~50 MB a cycle not copied).
            self.o, self.g, self.u, self.r, self.o2, self.relabeled = (
                tr.o, tr.g, tr.u, tr.r, tr.o2, tr.relabeled)
            self.variance = variance.copy()
            self._shared = False  # new arrays: the views handed out keep the old ones
        else:
            self._own()
            slots = (self.next + np.arange(n)) % self.capacity
            self.o[slots], self.g[slots], self.u[slots] = tr.o, tr.g, tr.u
            self.r[slots], self.o2[slots], self.relabeled[slots] = tr.r, tr.o2, tr.relabeled
            self.variance[slots] = variance
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)
        self.changed()

    def _adoptable(self, tr: Transitions) -> bool:
        """Arrays B_h can hold as they are: its own dtypes and shapes, C-contiguous."""
        return all(isinstance(a, np.ndarray) and a.dtype == mine.dtype and a.shape == mine.shape
                   and a.flags.c_contiguous and a.flags.writeable
                   for a, mine in zip(tr, (self.o, self.g, self.u, self.r, self.o2,
                                           self.relabeled), strict=True))

    def _own(self) -> None:
        """Before a write in place: arrays a state_dict handed out are copied first."""
        if self._shared:
            for name in self._ARRAYS:
                setattr(self, name, getattr(self, name).copy())
            self._shared = False

    def set_variance(self, variance: np.ndarray) -> None:
        """New variances for the transitions there are (a restored B_h rescored)."""
        self._own()
        self.variance[: self.size] = variance
        self.changed()

    def changed(self) -> None:
        """Drop what was derived from the contents (after any change of them)."""
        self._derived.clear()

    _ARRAYS = ("o", "g", "u", "r", "o2", "relabeled", "variance")

    def state_dict(self) -> dict[str, Any]:
        """Views of the arrays, which stay as they are (copy-on-write) for whoever holds them."""
        n = self.size
        self._shared = True
        return {**{name: getattr(self, name)[:n] for name in self._ARRAYS},
                "size": n, "next": self.next}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        n, nxt = int(state["size"]), int(state["next"])
        if not 0 <= n <= self.capacity or not 0 <= nxt < max(1, self.capacity):
            raise ValueError(f"checkpoint holds {n} HER transitions (next {nxt}), this B_h "
                             f"holds {self.capacity}")
        arrays = {name: np.asarray(state[name]) for name in self._ARRAYS}
        for name, arr in arrays.items():  # all checked before any is written
            mine = getattr(self, name)
            if arr.shape != (n, *mine.shape[1:]):
                raise ValueError(f"checkpoint's B_h {name} has shape {arr.shape}, expected "
                                 f"{(n, *mine.shape[1:])}")
        self._own()
        for name, arr in arrays.items():
            getattr(self, name)[:n] = arr
        self.size, self.next = n, nxt
        self.changed()

    def distribution(self, priority: TransitionPriority) -> tuple[np.ndarray, np.ndarray]:
        """(probabilities, CDF) over B_h's transitions, recomputed only after a change."""
        key = ("distribution", priority)
        if key not in self._derived:
            p = priority.probs(self.variance[: self.size])
            self._derived[key] = (p, cumulative(p))
        return self._derived[key]

    def sample(self, heads: int, batch_size: int, priority: TransitionPriority,
               rng: np.random.Generator, weighted: bool = True) -> Batch:
        """One minibatch per head, each drawn independently by priority: [K, B, ...]."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty HER buffer")
        p, cdf = self.distribution(priority)
        idx = sample_indices(p, (heads, batch_size), rng, cdf)
        tr = Transitions(o=self.o[idx], g=self.g[idx], u=self.u[idx], r=self.r[idx],
                         o2=self.o2[idx], relabeled=self.relabeled[idx])
        weights = loss_weights(p[idx]) if weighted else np.ones(idx.shape, np.float32)
        return Batch(tr, weights)

    def variance_by_origin(self) -> tuple[float, float]:
        """Mean Q variance of relabeled and of original transitions now in B_h (nan if none);
        computed once per change (the learner reads it with every minibatch)."""
        if ("by_origin",) not in self._derived:
            v, m = self.variance[: self.size], self.relabeled[: self.size]
            rel = float(v[m].mean()) if m.any() else float("nan")
            orig = float(v[~m].mean()) if (~m).any() else float("nan")
            self._derived[("by_origin",)] = (rel, orig)
        return self._derived[("by_origin",)]
