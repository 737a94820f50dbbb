"""The replay server on the bus: a thin shell around ReplayCore, the rate limiter and the scorer.

One thread owns all state. Zenoh callbacks only enqueue; requests that the rate limiter holds
back are parked and retried after every change, and answered 'busy' after `park_s` so the
client asks again (its query never times out while it is merely being held back).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
import zenoh

from bher.common import bus
from bher.common.codec import ProtocolError, encode, error_reply
from bher.common.config import TrainConfig
from bher.common.keys import Keys
from bher.common.messages import (
    InsertRequest,
    SampleRequest,
    decode_control,
    decode_insert,
    decode_sample_request,
    decode_weights,
    encode_batch,
    encode_metrics,
    encode_norm,
)
from bher.common.types import EnvSpec
from bher.replay.core import ReplayCore
from bher.replay.rate_limiter import RateLimiter
from bher.replay.relabel import RewardFn
from bher.replay.scorer import VarianceScorer

log = logging.getLogger("bher.replay")


class ReplayServer:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn,
                 session: zenoh.Session, keys: Keys, *, tolerance: float, ident: str = "0",
                 park_s: float = 2.0, device: str = "cpu", stats_every_s: float = 5.0) -> None:
        self.cfg, self.spec, self.keys, self.session = cfg, spec, keys, session
        self.core = ReplayCore(cfg, spec, reward_fn, np.random.default_rng(cfg.seed + 1))
        self.scorer = VarianceScorer(spec, cfg.agent, device)
        self.limiter = RateLimiter(cfg.cycle_episodes(), cfg.n_batches, tolerance)
        self.park_s, self.stats_every_s = park_s, stats_every_s
        self.errors: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.wait_s: Counter[str] = Counter()
        self.last_seq: dict[tuple[str, str], int] = {}  # (actor, instance): last acknowledged
        self.inserts_by_actor: Counter[str] = Counter()
        self._refill_due = 0.0
        self.parked: deque[tuple[str, zenoh.Query, Any, float]] = deque()
        self.stopped = threading.Event()
        self.inbox = bus.Inbox(session)
        self.inbox.queryable("insert", keys.insert)
        self.inbox.queryable("sample", keys.sample)
        self.inbox.queryable("stats", keys.stats)
        self.inbox.subscriber("critic", keys.critic_weights)
        self.inbox.subscriber("control", keys.control)
        self.metrics_pub = bus.publisher(session, keys.metrics("replay"))
        self.token = session.liveliness().declare_token(keys.alive("replay", ident))

    # -- requests ---------------------------------------------------------------------------

    def _fault(self, query: zenoh.Query | None, exc: ProtocolError, what: str) -> None:
        self.errors[exc.code] += 1
        log.warning("refused %s: %s (%s)", what, exc, exc.code)
        if query is not None:
            bus.reply_error(query, error_reply(exc.code, str(exc)))

    def _try_insert(self, query: zenoh.Query, req: InsertRequest, since: float) -> bool:
        n = req.episodes.n_episodes
        who = (req.actor, req.instance)
        if req.seq <= self.last_seq.get(who, -1):  # a resend of an acknowledged insert
            self.counts["duplicate_inserts"] += 1
            bus.reply(query, encode("insert_ok", {"stored": 0, "duplicate": True, "seq": req.seq,
                                                  "total_episodes": self.limiter.inserted,
                                                  "waited_s": 0.0}))
            return True
        if not self.limiter.can_insert(n):
            return False
        self.core.insert(req.episodes)
        self.limiter.insert(n)
        self.inserts_by_actor[req.actor] += n
        self.last_seq[who] = req.seq
        self._refill_due += n * self.cfg.refill() / self.cfg.cycle_episodes()
        if self._refill_due >= self.cfg.refill() - 1e-6:  # one cycle's worth of episodes is in
            self.core.refill(self.scorer)
            self._refill_due -= self.cfg.refill()
        waited = time.monotonic() - since
        self.wait_s["insert"] += waited
        self.counts["inserts"] += 1
        bus.reply(query, encode("insert_ok", {
            "stored": n, "duplicate": False, "seq": req.seq,
            "total_episodes": self.limiter.inserted, "waited_s": waited}))
        return True

    def _try_sample(self, query: zenoh.Query, req: SampleRequest, since: float) -> bool:
        if not self.limiter.can_sample() or self.core.her.size == 0:
            return False
        batch = self.core.sample(req.heads, req.batch_size)
        self.limiter.sample()
        waited = time.monotonic() - since
        self.wait_s["sample"] += waited
        rel, orig = self.core.her.variance_by_origin()
        info = {"waited_s": waited, "inserted": self.limiter.inserted,
                "sampled": self.limiter.sampled, "her_size": self.core.her.size,
                "critic_version": self.scorer.version, "her_variance_relabeled": rel,
                "her_variance_original": orig}
        norm = encode_norm(self.core.o_stats.state_dict(), self.core.g_stats.state_dict())
        bus.reply(query, encode_batch(batch, norm, info))
        return True

    def stats(self) -> dict[str, Any]:
        rel, orig = self.core.her.variance_by_origin()
        return {
            "inserted_episodes": self.limiter.inserted, "sampled_batches": self.limiter.sampled,
            "original_episodes": self.core.original.size,
            "original_transitions": self.core.original.n_transitions,
            "her_size": self.core.her.size, "critic_version": self.scorer.version,
            "parked": len(self.parked), "errors": dict(self.errors),
            "errors_total": sum(self.errors.values()), "duplicate_inserts":
            self.counts["duplicate_inserts"], "insert_wait_s": self.wait_s["insert"],
            "sample_wait_s": self.wait_s["sample"], "her_variance_relabeled": rel,
            "her_variance_original": orig, "inserts_by_actor": dict(self.inserts_by_actor),
        }

    def _handle(self, name: str, item: Any) -> None:
        now = time.monotonic()
        if name == "stats":
            bus.reply(item, encode("stats", self.stats()))
        elif name == "insert":
            try:
                req = decode_insert(bus.query_payload(item), self.spec, self.cfg.agent.heads,
                                    self.cfg.cycle_episodes())
            except ProtocolError as exc:
                return self._fault(item, exc, "insert")
            if not self._try_insert(item, req, now):
                self.parked.append(("insert", item, req, now))
        elif name == "sample":
            try:
                sreq = decode_sample_request(bus.query_payload(item), self.cfg.agent.heads)
            except ProtocolError as exc:
                return self._fault(item, exc, "sample request")
            if not self._try_sample(item, sreq, now):
                self.parked.append(("sample", item, sreq, now))
        elif name == "critic":
            try:
                w = decode_weights(item, "critic", self.scorer.params_like(),
                                   self.scorer.norm_like())
            except ProtocolError as exc:
                return self._fault(None, exc, "critic weights")
            if w.version >= self.scorer.version:
                self.scorer.load(w.params, w.norm, w.version)
        elif name == "control":
            try:
                if decode_control(item) == "stop":
                    log.info("stop requested on the bus")
                    self.stopped.set()
            except ProtocolError as exc:
                self._fault(None, exc, "control message")

    def _retry_parked(self) -> None:
        """Serve what the limiter now allows; answer 'busy' to what waited too long."""
        progress = True
        while progress and self.parked:
            progress = False
            for _ in range(len(self.parked)):
                kind, query, req, since = self.parked.popleft()
                served = (self._try_insert(query, req, since) if kind == "insert"
                          else self._try_sample(query, req, since))
                if served:
                    progress = True
                elif time.monotonic() - since > self.park_s:
                    self.counts[f"busy_{kind}"] += 1
                    bus.reply(query, encode("busy", {"waited_s": time.monotonic() - since}))
                else:
                    self.parked.append((kind, query, req, since))

    def fetch_critic(self) -> None:
        """Late start: ask the learner's queryable for the current critic (if it is up)."""
        try:
            payload = bus.request(self.session, self.keys.critic_weights, None, timeout=2.0)
            self._handle("critic", payload)
        except (bus.NoReply, bus.RemoteError):
            log.info("no learner yet; scoring with a random critic until its weights arrive")

    def serve(self, stop: threading.Event) -> None:
        log.info("replay serving %s (K=%d, B_o %d episodes, B_h %d, tolerance %s cycles)",
                 self.keys.root, self.cfg.agent.heads, self.core.original.capacity,
                 self.core.her.capacity, self.limiter.tolerance)
        self.fetch_critic()
        next_stats = time.monotonic() + self.stats_every_s
        while not (stop.is_set() or self.stopped.is_set()):
            item = self.inbox.get(timeout=0.05)
            if item is not None:
                try:
                    self._handle(*item)
                except Exception as exc:  # one bad request must never take the replay down
                    log.exception("error while handling %s", item[0])
                    self.errors["internal"] += 1
                    if isinstance(item[1], zenoh.Query):
                        bus.reply_error(item[1], error_reply("internal", repr(exc)[:500]))
            if self.parked:
                self._retry_parked()
            if time.monotonic() >= next_stats:
                self.metrics_pub.put(encode_metrics("replay", "stats", {
                    k: v for k, v in self.stats().items() if isinstance(v, int | float)}))
                next_stats = time.monotonic() + self.stats_every_s

    def close(self) -> None:
        for _, query, _, _ in self.parked:
            bus.reply(query, encode("busy", {"waited_s": 0.0}))
        self.parked.clear()
        self.inbox.close()
        bus.undeclare_all([self.metrics_pub, self.token])
