"""Which inserts the replay stores, and what waits: the dedup table, the warm-up quota, and
the requests parked while the rate limiter holds them back."""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

from bher.common.bus.messages import InsertRequest

log = logging.getLogger("bher.replay")

MAX_DEDUP_ENTRIES = 4096
"""(actor, instance) pairs whose last sequence number is kept for deduplication; a restarted
actor is a new instance, so the table would otherwise grow with every restart."""


class Admission:
    """A resend (seq not above the pair's last stored one) is acknowledged, not stored; warm-up
    episodes are stored up to the run's share (`warmup_quota`)."""

    def __init__(self, warmup_quota: int) -> None:
        self.last_seq: dict[tuple[str, str], int] = {}  # (actor, instance): last stored
        self.warmup_quota = warmup_quota
        self.warmup_inserted = 0
        # per actor id, its newest instance and the one before: an older instance inserting
        # again after a newer one is two live processes under one id, not a restart
        self._instances: dict[str, tuple[str, str]] = {}
        self.collisions: set[str] = set()  # ids two processes were seen to share

    def is_duplicate(self, req: InsertRequest) -> bool:
        return req.seq <= self.last_seq.get((req.actor, req.instance), -1)

    def beyond_warmup(self, req: InsertRequest) -> bool:
        """A warm-up insert past the run's share (e.g. a restarted actor plays it again)."""
        return req.warmup and (self.warmup_inserted + req.episodes.n_episodes
                               > self.warmup_quota)

    def _watch_instances(self, req: InsertRequest) -> None:
        if req.actor not in self._instances:
            self._instances[req.actor] = (req.instance, "")
            while len(self._instances) > MAX_DEDUP_ENTRIES:  # ids come from the wire
                self._instances.pop(next(iter(self._instances)))
            return
        newest, before = self._instances[req.actor]
        if req.instance == newest:
            return
        if req.instance == before and req.actor not in self.collisions:
            self.collisions.add(req.actor)
            log.warning("two processes insert as actor %r (instances %s and %s), so their "
                        "counts and deduplication are merged: give each its own --id (the "
                        "default, h<heads>.<host>, differs across hosts)", req.actor,
                        req.instance, newest)
        del self._instances[req.actor]  # most recent last: the oldest go first
        self._instances[req.actor] = (req.instance, newest)
        while len(self._instances) > MAX_DEDUP_ENTRIES:
            self._instances.pop(next(iter(self._instances)))

    def stored(self, req: InsertRequest) -> None:
        self._watch_instances(req)
        if req.warmup:
            self.warmup_inserted += req.episodes.n_episodes
        key = (req.actor, req.instance)
        self.last_seq.pop(key, None)  # most recently inserting last: the oldest go first
        self.last_seq[key] = req.seq
        while len(self.last_seq) > MAX_DEDUP_ENTRIES:
            self.last_seq.pop(next(iter(self.last_seq)))

    def state_dict(self) -> dict[str, Any]:
        return {"last_seq": [[a, i, s] for (a, i), s in self.last_seq.items()],
                "warmup_inserted": self.warmup_inserted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        last_seq = {(str(a), str(i)): int(s) for a, i, s in state["last_seq"]}
        self.warmup_inserted = int(state.get("warmup_inserted", 0))  # absent before warm-up
        self.last_seq = last_seq


class Parked(NamedTuple):
    kind: str  # "insert" or "sample"
    query: Any  # zenoh.Query
    req: Any
    since: float  # when the replay took it from its inbox


class Parking:
    """Requests the rate limiter holds back, bounded in count (a flood cannot grow memory);
    each waits at most `park_s` before it is answered busy, so its query never times out."""

    def __init__(self, max_parked: int, park_s: float) -> None:
        self.max_parked, self.park_s = max_parked, park_s
        self._queue: deque[Parked] = deque()
        self.cut_short = False  # the last retry stopped at its deadline: retry again soon

    def __len__(self) -> int:
        return len(self._queue)

    def park(self, item: Parked) -> bool:
        """False when full: the caller answers busy at once."""
        if len(self._queue) >= self.max_parked:
            return False
        self._queue.append(item)
        return True

    def holds(self, kind: str) -> bool:
        return any(p.kind == kind for p in self._queue)

    def retry(self, serve: Callable[[Parked], bool],
              in_order: frozenset[str] = frozenset({"sample"}),
              deadline: float | None = None) -> list[Parked]:
        """Serve what can be now, again while any was; returns those that waited too long
        (taken out: the caller answers them busy). Of the kinds `in_order` none is served
        before an older one of its kind (a learner takes its minibatches in the order it
        asked for them). Past `deadline` (time.monotonic) it stops, the rest parked in their
        order for the next retry: a burst the limiter lets through at once does not hold the
        caller's loop."""
        expired: list[Parked] = []
        self.cut_short = False
        progress = True
        while progress and self._queue:
            progress = False
            stuck: set[str] = set()  # kinds whose oldest could not be served in this pass
            n = len(self._queue)
            for visited in range(n):
                if deadline is not None and time.monotonic() > deadline:
                    # the unvisited are at the front, the visited ones kept (older) at the
                    # back: put those back in front, as they were
                    self._queue.rotate(-(n - visited))
                    self.cut_short = True
                    return expired
                item = self._queue.popleft()
                if item.kind not in stuck and serve(item):
                    progress = True
                    continue
                if item.kind in in_order:
                    stuck.add(item.kind)
                if time.monotonic() - item.since > self.park_s:
                    expired.append(item)
                else:
                    self._queue.append(item)
        return expired

    def drain(self) -> list[Parked]:
        items = list(self._queue)
        self._queue.clear()
        return items
