"""The learner's replay client over the bus, with minibatch requests in flight ahead of the
update that needs them (Reverb's max-in-flight samples, Acme's prefetch).

`prefetch` W requests are kept outstanding: while the learner updates on one minibatch, the
replay draws (and fsyncs the record of) the next W - 1. They are taken in the order they were
sent, which is the order the replay drew them (it serves sample requests first come, first
served, and none overtakes a parked one), so under `--sync` the learner's k-th update uses
the k-th draw whatever W is: B_h does not change within a cycle, and the replay holds a
request for the next cycle until that cycle's refill is in. A request answered 'busy' (held
back longer than the replay's park time) or not answered is sent again, behind the others.
Before each minibatch and while one is awaited, `idle(seconds)` runs: the learner answers its
own queries there, in its one thread.

W - 1 minibatches may be drawn and never used when the learner stops: a learner that resumes
from its checkpoint asks for them again, so each restart lets it run up to W - 1 minibatches
further ahead of the actors than the tolerance says.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError, decode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import decode_batch, encode_sample_request
from bher.common.config.flags import DEFAULT_PREFETCH
from bher.common.types import EnvSpec
from bher.learner.loop import Sample

log = logging.getLogger("bher.learner")

IDLE_SLICE_S = 0.002
"""How long `idle` may hold the wait for a minibatch's reply at a time: its reply is taken at
most this late."""


class BusReplay:
    """Sample requests to the replay service, W in flight, resent while it is busy or away
    (`stop` ends the wait)."""

    def __init__(self, session: zenoh.Session, keys: Keys, spec: EnvSpec, ident: str,
                 timeout_s: float, stop: Any, version: Callable[[], int] = lambda: -1,
                 prefetch: int = DEFAULT_PREFETCH,
                 idle: Callable[[float], None] = time.sleep) -> None:
        if prefetch < 1:
            raise ValueError(f"prefetch must be >= 1 (requests in flight), got {prefetch}")
        self.session, self.keys, self.spec, self.ident = session, keys, spec, ident
        self.timeout_s, self.stop, self.version = timeout_s, stop, version
        self.prefetch, self.idle = prefetch, idle
        self._flight: deque[Any] = deque()  # the replies of each request, oldest first
        self._reason = ""
        self.waited_s = 0.0  # the learner's time blocked on a minibatch, in all
        self.norm_count = -1  # the observation count of the replay's statistics last taken

    def _send(self, heads: int, batch_size: int) -> None:
        # the version lets the replay report the policy lag even when weights go out seldom
        req = encode_sample_request(self.ident, heads, batch_size, self.version(),
                                    self.norm_count)
        replies = self.session.get(self.keys.sample, payload=zenoh.ZBytes(req),
                                   timeout=self.timeout_s, congestion_control=bus.BLOCK)
        self._flight.append(replies)

    def _first_reply(self, replies: Any) -> dict[str, Any] | None:
        """The decoded reply, or None when none came (absent, or past the timeout); `idle`
        runs while it is awaited."""
        while True:
            try:
                reply = replies.try_recv()
            except zenoh.ZError:  # closed: every reply is in (none, if no replay is up)
                return None
            if reply is None:
                self.idle(IDLE_SLICE_S)
                continue
            if reply.ok is not None:
                return decode(bytes(reply.ok.payload.to_bytes()))
            raw = bytes(reply.err.payload.to_bytes())
            if raw == bus.ZENOH_TIMEOUT:
                return None
            try:
                msg = decode(raw, "error")
                code, text = str(msg.get("code")), str(msg.get("error"))
            except ProtocolError:
                code, text = "error", raw[:200].decode("utf-8", "replace")
            if code in bus.RETRYABLE:
                self._say(f"the replay refused for now ({code}: {text}); retrying")
                self.stop.wait(1.0)
                return None
            # e.g. a replay configured with another K
            raise ValueError(f"the replay refused the sample request: {code}: {text}")

    def _say(self, reason: str) -> None:
        if reason != self._reason:
            log.warning(reason)
            self._reason = reason

    def sample(self, heads: int, batch_size: int) -> Sample:
        self.idle(0.0)  # between updates: what arrived meanwhile
        t0 = time.monotonic()
        while not self.stop.is_set():
            while len(self._flight) < self.prefetch:
                self._send(heads, batch_size)
            msg = self._first_reply(self._flight.popleft())
            if msg is None or msg.get("type") == "busy":
                if msg is None and not self.stop.is_set():
                    self._say(f"waiting for the replay (no reply on {self.keys.sample})")
                continue  # sent again, behind the others in flight
            if self._reason:
                log.info("replay answered again after %.1f s", time.monotonic() - t0)
                self._reason = ""
            batch, norm, info = decode_batch(msg, self.spec, heads, batch_size)
            self.waited_s += time.monotonic() - t0
            if norm is None:  # unchanged: the learner holds them
                return Sample(batch, None, None, info)
            self.norm_count = int(norm["o"]["count"])
            return Sample(batch, norm["o"], norm["g"], info)
        raise InterruptedError("stopped while waiting for the replay")
