"""Following the learner's weights, written once for the actors, the evaluator and the replay.

The learner publishes `policy` and `critic` weights after every cycle and answers a query on the
same keys with the latest ones (for processes that join late). A follower takes a publication
when its version is newer than the one it holds, or when it comes from another learner process
(a restarted learner resumes at its checkpoint's version, which may be older).
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import torch
import zenoh

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    TRUNK,
    Weights,
    decode_weights,
    head_part,
    is_head_tensor,
    policy_parts,
)

log = logging.getLogger("bher.weights")

MAX_QUEUED_EPOCHS = 64
"""Epoch-closing weights a follower that keeps them (the evaluator) holds at most."""


class WeightsFollower:
    """The newest weights of one kind (`policy` or `critic`).

    `load` receives every accepted publication. With `keep_epochs`, the publications that close
    an epoch are also queued in `epoch_weights`, whether or not they were newest (the evaluator
    evaluates each epoch's weights, in order).
    """

    def __init__(self, session: zenoh.Session, key: str, kind: str,
                 params_like: dict[str, torch.Tensor], norm_like: dict[str, torch.Tensor],
                 load: Callable[[Weights], None], *, keep_epochs: bool = False) -> None:
        self.session, self.key, self.kind = session, key, kind
        self.params_like, self.norm_like, self.load = params_like, norm_like, load
        self.keep_epochs = keep_epochs
        self.epoch_weights: deque[Weights] = deque()
        self.version = -1  # none yet
        self.instance = ""  # the learner process the current weights came from
        self.received = 0  # publications accepted so far

    def offer(self, payload: bytes) -> bool:
        """Decode a publication (ProtocolError if it does not fit) and take it if it is newer
        or from another learner process. True when it was taken."""
        w = decode_weights(payload, self.kind, self.params_like, self.norm_like)
        taken = w.version > self.version or w.instance != self.instance
        if taken:
            if self.instance and w.instance != self.instance:
                log.info("%s weights from a new learner process (version %d)", self.kind,
                         w.version)
            self.load(w)
            self.version, self.instance = w.version, w.instance
            self.received += 1
        if w.epoch > 0 and self.keep_epochs:
            if len(self.epoch_weights) >= MAX_QUEUED_EPOCHS:  # bounded: the oldest goes
                dropped = self.epoch_weights.popleft()
                log.warning("epoch %d's weights dropped: %d epochs' weights already wait",
                            dropped.epoch, MAX_QUEUED_EPOCHS)
            self.epoch_weights.append(w)
        return taken

    def fetch(self, timeout: float = 2.0) -> bool:
        """Ask the learner for its latest weights (a late join). False when no learner answered
        or its answer was refused; a bad answer is logged, never raised."""
        try:
            return self.offer(bus.request(self.session, self.key, None, timeout))
        except (bus.NoReply, bus.RemoteError) as exc:
            log.debug("no %s weights from the learner: %s", self.kind, exc)
        except ProtocolError as exc:
            log.warning("bad %s weights from the learner: %s", self.kind, exc)
        return False


class PolicyPartsFollower:
    """The newest policy weights of the heads one process plays, taken as parts: the trunk
    (with the input normalizer) and each of those heads, each on a key of its own, so that the
    bytes of the other heads never reach this process (nor, behind a router per host, its
    host). A version is taken, by the rule of `WeightsFollower`, once every part of it from one
    learner process is in; the heads it does not play keep whatever they held."""

    MAX_PENDING = 4  # versions being assembled at once (older ones are dropped)

    def __init__(self, session: zenoh.Session, keys: Keys, heads: list[int],
                 params_like: dict[str, torch.Tensor], norm_like: dict[str, torch.Tensor],
                 current: Callable[[], dict[str, torch.Tensor]],
                 load: Callable[[Weights], None]) -> None:
        self.session, self.keys = session, keys
        n_heads = next(v.shape[0] for k, v in params_like.items() if is_head_tensor(k))
        like = policy_parts(params_like, n_heads)
        self.parts = [TRUNK, *(head_part(h) for h in sorted(set(heads)))]
        self.likes = {p: like[p] for p in self.parts}
        self.norm_like, self.current, self.load = norm_like, current, load
        self._heads = {head_part(h): h for h in set(heads)}
        self._pending: dict[tuple[str, int], dict[str, Weights]] = {}
        self.version, self.instance = -1, ""
        self.received = 0

    def keys_of_parts(self) -> dict[str, str]:
        return {p: self.keys.policy_part(p) for p in self.parts}

    def offer(self, part: str, payload: bytes) -> bool:
        """Decode one part (ProtocolError if it does not fit its key's part); True when it
        completed a version that was taken."""
        if part not in self.likes:
            raise ProtocolError("bad_field", f"part {part[:20]!r} is not one this process plays")
        w = decode_weights(payload, "policy", self.likes[part],
                           self.norm_like if part == TRUNK else {}, expect_part=part)
        if not (w.version > self.version or w.instance != self.instance):
            return False
        got = self._pending.setdefault((w.instance, w.version), {})
        got[part] = w
        if len(got) < len(self.parts):
            while len(self._pending) > self.MAX_PENDING:  # bounded: the oldest goes
                self._pending.pop(min(self._pending, key=lambda iv: iv[1]))
            return False
        del self._pending[(w.instance, w.version)]
        params = {k: v.clone() for k, v in self.current().items()}
        params.update(got[TRUNK].params)
        for p, h in self._heads.items():
            for name, value in got[p].params.items():
                params[name][h] = value
        if self.instance and w.instance != self.instance:
            log.info("policy weights from a new learner process (version %d)", w.version)
        self.load(w._replace(params=params, norm=got[TRUNK].norm, part=""))
        self.version, self.instance = w.version, w.instance
        self.received += 1
        self._pending = {iv: g for iv, g in self._pending.items()
                         if iv[0] != w.instance or iv[1] > w.version}
        return True

    def fetch(self, timeout: float = 2.0) -> bool:
        """A late join: ask the learner for the latest of every part."""
        taken = False
        for part, key in self.keys_of_parts().items():
            try:
                taken = self.offer(part, bus.request(self.session, key, None, timeout)) or taken
            except (bus.NoReply, bus.RemoteError) as exc:
                log.debug("no policy part %s from the learner: %s", part, exc)
                return False
            except ProtocolError as exc:
                log.warning("bad policy part %s from the learner: %s", part, exc)
                return False
        return taken
