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
from bher.common.bus.messages import Weights, decode_weights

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
