"""Asynchronous refills scored beside the replay's serve thread (the replay issue's "scoring
off the serve thread"): BHER's second compute after the learner's updates.

The caller's thread draws the candidates (`ReplayCore.draw_owed`: B_o's ring is overwritten
meanwhile, so the candidates are a copy) and hands them, with a copy of the critic and of the
input statistics as they are now, to W scorer threads, each scoring its slice with a critic of
its own; the caller pushes the scored transitions into B_h whole (`poll`) while it has gone on
acknowledging inserts and serving minibatches from the B_h it had. torch releases the GIL in
its kernels, so W threads score on W cores. Pure algorithm: no bus.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import NamedTuple

import numpy as np
import torch

from bher.common.types import Transitions
from bher.replay.scorer import VarianceScorer, score

log = logging.getLogger("bher.replay")


class Scored(NamedTuple):
    transitions: Transitions
    variance: np.ndarray
    version: int  # of the critic that scored them
    wall_s: float  # from the hand-over to the last slice scored


class Refiller:
    def __init__(self, scorer: VarianceScorer, workers: int,
                 on_done: Callable[[], None] | None = None) -> None:
        """`scorer`: the replay's own (the critic as last offered, its device and precision);
        `on_done`: called from a scorer thread when a refill is scored (e.g. to wake the serve
        loop)."""
        if workers < 1:
            raise ValueError(f"scorer workers must be >= 1, got {workers}")
        self.scorer, self.workers, self.on_done = scorer, workers, on_done
        self._critics = [copy.deepcopy(scorer.critic) for _ in range(workers)]
        self._norms = [copy.deepcopy(scorer.norm) for _ in range(workers)]
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="bher-scorer")
        self._parts: list[Future[np.ndarray]] = []
        self._tr: Transitions | None = None
        self._version, self._t0 = -1, 0.0
        self.pending_n = 0  # transitions handed over and not yet pushed
        self.last_wall_s = 0.0

    @property
    def busy(self) -> bool:
        return self._tr is not None

    def submit(self, tr: Transitions) -> None:
        """Score `tr` with the critic and statistics the scorer has now."""
        if self.busy:
            raise RuntimeError("a refill is being scored already")
        s = self.scorer
        params = {k: v.detach().clone() for k, v in s.critic.state_dict().items()}
        o, g = s.stats
        stats = (o.torch_stats(s.device), g.torch_stats(s.device))
        n = tr.r.shape[0]
        bounds = np.linspace(0, n, self.workers + 1).astype(int)
        self._tr, self._version, self._t0 = tr, s.version, time.perf_counter()
        self.pending_n = n
        self._parts = []
        for i in range(self.workers):
            lo, hi = int(bounds[i]), int(bounds[i + 1])
            part = Transitions(*(a[lo:hi] for a in tr))
            fut = self._pool.submit(self._score, i, params, stats, part)
            self._parts.append(fut)
        if self.on_done is not None:
            last = self._parts

            def done(_: Future[np.ndarray]) -> None:
                if all(f.done() for f in last) and self.on_done is not None:
                    self.on_done()

            for fut in self._parts:
                fut.add_done_callback(done)

    def _score(self, i: int, params: dict[str, torch.Tensor],
               stats: tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
               part: Transitions) -> np.ndarray:
        if part.r.shape[0] == 0:
            return np.zeros(0, np.float64)
        critic, norm = self._critics[i], self._norms[i]
        critic.load_state_dict(params)
        norm.set_stats(*stats)
        return score(critic, norm, part, self.scorer.device, self.scorer.precision)

    def poll(self, wait: bool = False) -> Scored | None:
        """The scored refill once every slice is done (with `wait`, after waiting for it);
        None while it is being scored, or when none was handed over. A slice that raised
        raises here."""
        if self._tr is None:
            return None
        if not wait and not all(f.done() for f in self._parts):
            return None
        variance = np.concatenate([f.result() for f in self._parts])
        out = Scored(self._tr, variance, self._version, time.perf_counter() - self._t0)
        self._tr, self._parts, self.pending_n = None, [], 0
        self.last_wall_s = out.wall_s
        return out

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
