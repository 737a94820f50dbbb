"""The learner's weights go out from a thread of their own, so that its update loop never waits
on the network: a put under CongestionControl.BLOCK returns only once the slowest subscriber's
link has taken the message (2.4 MB per network for FetchReach's 8 heads, to every actor).

The learner hands each version to `offer` as a function that encodes its messages (over a
copy of the weights taken at the hand-over) and goes on; the thread encodes and puts them.
Asynchronous runs send only the newest version waiting (an older one that was not sent yet is
dropped: an actor wants the newest weights, and the replay's critic likewise). Lock-step runs
(`every`) send every version, in order: the actors wait for each, and none can be dropped
anyway, since the learner cannot start cycle c + 1 before the actors have played cycle c + 1
with version c.
`flush` waits until everything offered is out (before the learner announces the end).

This is the one pattern for work beside a component's loop (as the replay's scorer threads,
checkpoint writer and syncer): a worker thread owned by the component, fed by the loop,
never reading the component's state, and stopped by its `close`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import torch

from bher.common.bus import session as bus
from bher.common.bus.codec import encode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import TRUNK, encode_weights, policy_parts

log = logging.getLogger("bher.learner")

States = list[dict[str, torch.Tensor]]
"""One version's tensors: the actor's, the critic's and the input normalizer's."""


def encode_version(states: States, heads: int, version: int, epoch: int,
                   instance: str) -> list[bytes]:
    """A version's messages, in the publishers' order: the policy's parts (the trunk with the
    normalizer, then each head), the whole policy, the critic (without the normalizer: its
    reader, the replay, holds the statistics)."""
    actor, critic, norm = states
    parts = [encode_weights("policy", version, epoch, params, norm if part == TRUNK else {},
                            instance, part)
             for part, params in policy_parts(actor, heads).items()]
    return [*parts, encode_weights("policy", version, epoch, actor, norm, instance),
            encode_weights("critic", version, epoch, critic, {}, instance)]


def weights_publishers(session: Any, keys: Keys, parts: Sequence[str]) -> list[Any]:
    """The publishers of a version's messages, in `encode_version`'s order."""
    return [*(bus.publisher(session, keys.policy_part(p)) for p in parts),
            bus.publisher(session, keys.policy_weights),
            bus.publisher(session, keys.critic_weights)]


def weights_queryables(inbox: bus.Inbox, keys: Keys) -> None:
    """The late joiners' queries for the latest weights, as `answer_weights_query` names
    them (they carry nothing)."""
    small = bus.SMALL_MESSAGE_BYTES
    inbox.queryable("policy", keys.policy_weights, small)
    inbox.queryable("critic", keys.critic_weights, small)
    inbox.queryable("part", keys.policy_part("*"), small)


def copy_states(dst: Sequence[dict[str, torch.Tensor]],
                src: Sequence[dict[str, torch.Tensor]]) -> None:
    """`dst` (tensors of `src`'s names and shapes) takes `src`'s values, in place: one call
    for all of them, since each torch call releases the GIL and takes it back."""
    with torch.no_grad():
        torch._foreach_copy_([d[k] for s, d in zip(src, dst, strict=True) for k in s],
                             [v for s in src for v in s.values()])


def answer_weights_query(name: str, query: Any, latest: Sequence[bytes],
                         parts: Sequence[str]) -> None:
    """A late joiner's query for the latest weights ("policy", "critic" or "part"), answered
    from `latest` (a version's messages as `encode_version` orders them), or `not_ready`."""
    try:
        if bus.refuse_oversized(query):  # the payload is ignored, but bounded
            return
        at = {"policy": len(parts), "critic": len(parts) + 1}.get(name)
        if at is None:  # a part: the last chunk of the key asked for
            part = bus.query_key(query).rsplit("/", 1)[-1]
            at = list(parts).index(part) if part in parts else None
        payload = latest[at] if latest and at is not None else None
        if payload is None:
            bus.reply_error(query, encode("error", {"code": "not_ready",
                                                    "error": "no weights yet"}))
        else:
            bus.reply(query, payload)
    except Exception as exc:  # no query may stop the publisher
        log.warning("ignored a bad %s query: %s", name, exc)


class WeightsPublisher:
    def __init__(self, publishers: Sequence[Any], every: bool = False) -> None:
        """`publishers`: Zenoh publishers (anything with `put(bytes)`), one per message of a
        version (policy, critic)."""
        self.publishers, self.every = list(publishers), every
        self._queue: deque[tuple[Callable[[], Sequence[bytes]],
                                 Callable[[], None] | None]] = deque()
        self._cv = threading.Condition()
        self._in_flight = False
        self._closed = False
        self.sent = self.dropped = 0
        self.put_s_max = 0.0  # the longest one version's encoding and puts took (this thread)
        self.latest: list[bytes] = []  # the newest version's messages once encoded
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="bher-publish", daemon=True)
        self._thread.start()

    def offer(self, encode: Callable[[], Sequence[bytes]],
              release: Callable[[], None] | None = None) -> None:
        """One version: `encode()` gives its messages, in the publishers' order (called on the
        publisher's thread, and not at all for a version superseded before it went out);
        `release()` is called once `encode` has run or the version was dropped (the copy it
        encodes from can be used again: `Snapshots`). Returns at once."""
        with self._cv:
            if self._closed:
                raise RuntimeError("the weights publisher is closed")
            if not self.every and self._queue:  # an older version not sent yet: superseded
                self.dropped += len(self._queue)
                for _, dropped in self._queue:
                    if dropped is not None:
                        dropped()
                self._queue.clear()
            self._queue.append((encode, release))
            self._cv.notify_all()

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closed)
                if not self._queue:
                    return  # closed, and everything sent
                encode, release = self._queue.popleft()
                self._in_flight = True
            t0 = time.perf_counter()
            try:
                try:
                    payloads = list(encode())
                finally:
                    if release is not None:
                        release()
                if len(payloads) != len(self.publishers):
                    raise ValueError(f"{len(payloads)} messages for {len(self.publishers)} "
                                     "publishers")
                with self._cv:
                    self.latest = payloads
                for pub, payload in zip(self.publishers, payloads, strict=True):
                    pub.put(payload)
            except Exception as exc:  # e.g. the session closed under it: said, not raised here
                self.error = exc
                log.warning("publishing weights failed: %s", exc)
            with self._cv:
                self.put_s_max = max(self.put_s_max, time.perf_counter() - t0)
                self.sent += 1
                self._in_flight = False
                self._cv.notify_all()

    def flush(self, timeout: float = 60.0) -> bool:
        """Wait until every version offered is sent (or dropped); False after `timeout`."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._in_flight, timeout)

    def close(self, timeout: float = 60.0) -> None:
        """Send what is waiting, then stop the thread."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout)


class Snapshots:
    """The copies of the weights the learner hands to the publisher, from a pool: a copy the
    publisher has encoded (or dropped) is filled again in place, with one `_foreach_copy_`.
    Cloning every tensor cost the update loop a fresh 4.8 MB (FetchReach's policy and
    critic: page faults) and a GIL release and reacquisition per tensor, each a chance to
    wait for the publisher thread (docs/scaling.md, the publish stall). The pool holds as
    many copies as are in use at once: being filled, queued, being encoded."""

    def __init__(self) -> None:
        self._free: list[list[dict[str, torch.Tensor]]] = []
        self._lock = threading.Lock()
        self.allocated = 0

    def take(self, states: Sequence[dict[str, torch.Tensor]]
             ) -> tuple[list[dict[str, torch.Tensor]], Callable[[], None]]:
        """A copy of `states` as they are now, and the function that gives it back."""
        with self._lock:
            copy = self._free.pop() if self._free else None
        if copy is None or any(d.keys() != c.keys() for d, c in zip(states, copy, strict=True)):
            with torch.no_grad():
                copy = [{k: v.detach().clone() for k, v in d.items()} for d in states]
            self.allocated += 1
        else:
            copy_states(copy, states)

        def release() -> None:
            with self._lock:
                self._free.append(copy)
        return copy, release


class ThreadPublisher:
    """The weights from a thread of the learner's process: `Snapshots` copies, encoded and put
    by a `WeightsPublisher`. The learner's one loop answers the late joiners from `latest`.
    (`PublisherProcess`, learner/publish_process.py, is the same interface in a child.)"""

    def __init__(self, publishers: Sequence[Any], heads: int) -> None:
        self.heads = heads
        self.publisher = WeightsPublisher(publishers)
        self.snapshots = Snapshots()

    @property
    def every(self) -> bool:
        return self.publisher.every

    @every.setter
    def every(self, value: bool) -> None:
        self.publisher.every = value

    @property
    def latest(self) -> list[bytes]:
        return self.publisher.latest

    @property
    def sent(self) -> int:
        return self.publisher.sent

    @property
    def dropped(self) -> int:
        return self.publisher.dropped

    @property
    def put_s_max(self) -> float:
        return self.publisher.put_s_max

    def offer_states(self, states: States, version: int, epoch: int, instance: str) -> None:
        copy, release = self.snapshots.take(states)  # the next update changes them
        heads = self.heads
        self.publisher.offer(lambda: encode_version(copy, heads, version, epoch, instance),
                             release)

    def flush(self, timeout: float = 60.0) -> bool:
        return self.publisher.flush(timeout)

    def close(self, timeout: float = 60.0) -> None:
        self.publisher.close(timeout)
