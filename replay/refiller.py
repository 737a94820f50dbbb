"""Asynchronous refills scored beside the replay's serve thread: BHER's second compute after
the learner's updates.

A refill of n transitions is drawn by the caller's thread in slices of at most `CHUNK` rows
(`ReplayCore.draw`: B_o's ring is overwritten meanwhile, so each slice is a copy of what it
held then, and no slice holds the serve thread for long), and each slice goes to one of W
scorer threads as soon as it is drawn. A scorer copies its slice into the refill's arrays and
scores it with a critic of its own, loaded with the critic and input statistics the refill
began with. Once every slice is in and scored, the caller pushes the arrays into B_h whole
(`poll`, `HERBuffer.push` adopts them: no copy). torch releases the GIL in its kernels, so W
threads score on W cores. Pure algorithm: no bus.

This is the one pattern for work beside a component's loop (the learner's weights publisher,
the replay's checkpoint writer and its syncer are the others): a worker thread owned by the
component, fed by the loop, never reading the component's state, and stopped by its `close`.
"""

from __future__ import annotations

import copy
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np
import torch

from bher.common.types import Transitions
from bher.replay.scorer import VarianceScorer, score

CHUNK = 4096
"""Rows the caller draws per slice (HandReach: about 2.5 MB, a few ms; 10 ms and more on
cores busy with actors, which the serve loop's turn waits for)."""


class Scored(NamedTuple):
    transitions: Transitions
    variance: np.ndarray
    version: int  # of the critic that scored them
    wall_s: float  # from the refill's start to its last slice scored


class Refiller:
    def __init__(self, scorer: VarianceScorer, workers: int,
                 on_done: Callable[[], None] | None = None) -> None:
        """`scorer`: the replay's own (the critic as last offered, its device and precision);
        `on_done`: called from a scorer thread when a refill is scored (e.g. to wake the serve
        loop)."""
        if workers < 1:
            raise ValueError(f"scorer workers must be >= 1, got {workers}")
        self.scorer, self.workers, self.on_done = scorer, workers, on_done
        self._free: list[int] = list(range(workers))  # critic copies not in use
        self._critics = [copy.deepcopy(scorer.critic) for _ in range(workers)]
        self._norms = [copy.deepcopy(scorer.norm) for _ in range(workers)]
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="bher-scorer")
        self._reset()

    def _reset(self) -> None:
        self._n = 0  # transitions of the refill under way (0: none)
        self._drawn = 0
        self._arrays: Transitions | None = None
        self._variance = np.zeros(0)
        self._parts: list[Future[None]] = []
        self._params: dict[str, torch.Tensor] = {}
        self._stats: Any = None
        self._version, self._t0 = -1, 0.0

    @property
    def busy(self) -> bool:
        """A refill is under way (being drawn or scored)."""
        return self._n > 0

    @property
    def wanted(self) -> int:
        """Rows still to draw for the refill under way (0: all are in)."""
        return self._n - self._drawn

    @property
    def pending_n(self) -> int:
        return self._n

    def begin(self, n: int) -> None:
        """A refill of n transitions, scored with the critic and statistics there are now."""
        if self.busy:
            raise RuntimeError("a refill is under way already")
        if n < 1:
            raise ValueError("a refill needs at least one transition")
        s = self.scorer
        self._params = {k: v.detach().clone() for k, v in s.critic.state_dict().items()}
        o, g = s.stats
        self._stats = (o.torch_stats(s.device), g.torch_stats(s.device))
        self._n, self._drawn, self._version, self._t0 = n, 0, s.version, time.perf_counter()
        self._variance = np.zeros(n, np.float64)

    def add(self, part: Transitions) -> None:
        """The next slice of the refill, drawn by the caller (at most `wanted` rows)."""
        m = part.r.shape[0]
        if not 0 < m <= self.wanted:
            raise ValueError(f"a slice of {m} rows; the refill wants {self.wanted} more")
        if self._arrays is None:  # the refill's own arrays, which B_h then adopts
            self._arrays = Transitions(*(np.empty((self._n, *a.shape[1:]), a.dtype)
                                         for a in part))
        lo = self._drawn
        self._drawn += m
        fut = self._pool.submit(self._score, part, lo)
        self._parts.append(fut)
        if self.on_done is not None and self.wanted == 0:
            parts = list(self._parts)

            def done(_: Future[None]) -> None:
                if all(f.done() for f in parts) and self.on_done is not None:
                    self.on_done()

            for f in parts:
                f.add_done_callback(done)

    def _score(self, part: Transitions, lo: int) -> None:
        assert self._arrays is not None
        hi = lo + part.r.shape[0]
        for dst, src in zip(self._arrays, part, strict=True):
            dst[lo:hi] = src
        with self._lock:
            i = self._free.pop()
        try:
            critic, norm = self._critics[i], self._norms[i]
            critic.load_state_dict(self._params)
            norm.set_stats(*self._stats)
            view = Transitions(*(a[lo:hi] for a in self._arrays))
            self._variance[lo:hi] = score(critic, norm, view, self.scorer.device,
                                          self.scorer.precision)
        finally:
            with self._lock:
                self._free.append(i)

    def poll(self, wait: bool = False) -> Scored | None:
        """The scored refill once every slice is in and scored (with `wait`, after waiting for
        the slices in); None while it is under way, or when there is none. A slice that
        raised raises here."""
        if not self.busy or self.wanted > 0:
            return None
        if not wait and not all(f.done() for f in self._parts):
            return None
        for f in self._parts:
            f.result()
        assert self._arrays is not None
        out = Scored(self._arrays, self._variance, self._version,
                     time.perf_counter() - self._t0)
        self._reset()
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
