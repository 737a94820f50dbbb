"""The replay server on the bus: a thin shell around ReplayCore, the rate limiter and the scorer.

One thread owns all state. Zenoh callbacks only enqueue; requests that the rate limiter holds
back are parked (`admission.Parking`) and retried after every change, and answered 'busy' after
`park_s` so the client asks again (its query never times out while it is merely being held
back). Which inserts are stored is `admission`'s; what is kept on disk, with a data directory,
is `durability`'s: every accepted insert is in the episode log, fsynced before it is
acknowledged, and a restart restores everything acknowledged, even after SIGKILL.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError, decode, encode, error_reply
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    InsertRequest,
    SampleRequest,
    decode_control,
    decode_insert,
    decode_sample_request,
    encode_batch,
    encode_metrics,
    encode_norm,
    insert_bytes_bound,
    weights_bytes_bound,
)
from bher.common.bus.weights import WeightsFollower
from bher.common.config import memory
from bher.common.config.settings import TrainConfig, rows_for
from bher.common.types import EnvSpec
from bher.replay import faults
from bher.replay.admission import Admission, Parked, Parking
from bher.replay.build import make_replay
from bher.replay.durability import SAMPLED_RECORD, Durability
from bher.replay.rate_limiter import RateLimiter
from bher.replay.relabel import RewardFn
from bher.replay.staging import RoundStage

log = logging.getLogger("bher.replay")


class ReplayServer:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn,
                 session: zenoh.Session, keys: Keys, *, tolerance: float, ident: str = "0",
                 park_s: float = 2.0, device: str = "cpu", stats_every_s: float = 5.0,
                 data_dir: Path | None = None, checkpoint_s: float = 60.0,
                 max_parked: int = 4096, min_free_bytes: int = 16 << 20,
                 segment_bytes: int = 64 << 20) -> None:
        self.cfg, self.spec, self.keys, self.session = cfg, spec, keys, session
        self.core, self.scorer = make_replay(cfg, spec, reward_fn, device)
        # --sync: each round's inserts stored together, in head order (as bher train does)
        self.stage: RoundStage[tuple[InsertRequest, bytes]] | None = (
            RoundStage(rows_for(list(range(cfg.agent.heads)), cfg)) if tolerance == 0 else None)
        self._restoring = False
        self.critic = WeightsFollower(session, keys.critic_weights, "critic",
                                      self.scorer.critic.state_dict(),
                                      self.scorer.norm.state_dict(),
                                      lambda w: self.scorer.load(w.params, w.version))
        self.limiter = RateLimiter(cfg.cycle_episodes(), cfg.n_batches, tolerance)
        self.stats_every_s = stats_every_s
        self.errors: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.wait_s: Counter[str] = Counter()
        # random_init episodes: stored outside the rate limiter's count, up to this run's share
        self.admission = Admission(cfg.warmup_rounds() * cfg.cycle_episodes())
        self.inserts_by_actor: Counter[str] = Counter()
        # cycles between the weights that played an episode and the critic that scored it
        self.lag_last = self.lag_sum = self.lag_max = 0
        self.learner_version = -1  # the newest sample request's version (-1: not said)
        self.samples_by_learner: Counter[str] = Counter()
        self.parking = Parking(max_parked, park_s)
        self._acks: list[tuple[zenoh.Query, bytes]] = []  # sent once the log is synced
        self.stopped = threading.Event()
        self.data_dir, self.checkpoint_s = data_dir, checkpoint_s
        self.store: Durability | None = None
        self.restored = {"checkpoint_episodes": 0, "log_episodes": 0, "log_samples": 0}
        if data_dir is not None:
            faults.arm()  # test-only: unset in production
            self.store = Durability(Path(data_dir), min_free_bytes=min_free_bytes,
                                    segment_bytes=segment_bytes)
            try:
                self._restore()
            except BaseException:
                self.store.close()
                raise
        # every key refuses, before copying it, a message bigger than a valid one can be
        small = bus.SMALL_MESSAGE_BYTES
        self.inbox = bus.Inbox(session)
        self.inbox.queryable("insert", keys.all_inserts,
                             insert_bytes_bound(spec, cfg.cycle_episodes()))
        # the learner (and an operator) before the actors: inserts can wait, the learner's
        # minibatch is what the whole run waits for
        self.inbox.queryable("sample", keys.sample, small, urgent=True)
        self.inbox.queryable("stats", keys.stats, small, urgent=True)
        self.inbox.subscriber("critic", keys.critic_weights, max_item_bytes=weights_bytes_bound(
            self.scorer.critic.state_dict(), self.scorer.norm.state_dict()), urgent=True)
        self.inbox.subscriber("control", keys.control, max_item_bytes=small, urgent=True)
        self.metrics_pub = bus.publisher(session, keys.metrics("replay"))
        self.token = session.liveliness().declare_token(keys.alive("replay", ident))

    # -- requests ---------------------------------------------------------------------------

    def _fault(self, query: zenoh.Query | None, exc: ProtocolError, what: str) -> None:
        self.errors[exc.code] += 1
        log.warning("refused %s: %s (%s)", what, exc, exc.code)
        if query is not None:
            bus.reply_error(query, error_reply(exc.code, str(exc)))

    def _apply_insert(self, req: InsertRequest, raw: bytes = b"") -> None:
        """Count an accepted insert and store it (also when replaying the log after a
        restart); under --sync it is stored once its round is complete."""
        n = req.episodes.n_episodes
        if not req.warmup:
            self.limiter.insert(n)
        self.inserts_by_actor[req.actor] += n
        self.admission.stored(req)
        if self.stage is None:
            # warm-up episodes owe B_h no refill and the learner no cycle (random_init); what
            # policy episodes owe is drawn when the learner next asks (_try_sample)
            self.core.insert(req.episodes, warmup=req.warmup)
        else:
            self.stage.add(req.heads, req.episodes, req.warmup, (req, raw))
            self._store_rounds()

    def _store_rounds(self) -> None:
        """--sync: store every complete round; refill B_h once the critic of the round's
        version is in (Algorithm 2 scores cycle c's refill with the critic after c - 1 cycles,
        published with the weights the round was played with)."""
        assert self.stage is not None
        while True:
            if self.core.refill_owed:
                if self._awaits_critic() and not self._restoring:
                    return  # retried when the critic arrives
                self.core.refill_if_due(self.scorer)
            rnd = self.stage.pop_round()
            if rnd is None:
                return
            self.core.insert(rnd.episodes, warmup=rnd.warmup)

    def _awaits_critic(self) -> bool:
        return (self.stage is not None and self.core.refill_owed
                and self.scorer.version < self.core.inserted // self.cfg.cycle_episodes() - 1)

    def _round_pending(self) -> bool:
        """--sync: inserts that are not stored yet, or a refill that waits for its critic."""
        return self.stage is not None and (
            len(self.stage) > 0 or self.core.refill_owed)

    def _try_insert(self, query: zenoh.Query, item: tuple[InsertRequest, bytes],
                    since: float) -> bool:
        req, raw = item
        if self.admission.is_duplicate(req):  # a resend
            self.counts["duplicate_inserts"] += 1
            self._acks.append((query, encode("insert_ok", {
                "stored": 0, "duplicate": True, "seq": req.seq,
                "total_episodes": self.limiter.inserted, "waited_s": 0.0})))
            return True
        if self.admission.beyond_warmup(req):  # the run's warm-up is complete: not stored
            self.counts["warmup_beyond_quota"] += 1
            self._acks.append((query, encode("insert_ok", {
                "stored": 0, "duplicate": False, "seq": req.seq,
                "total_episodes": self.limiter.inserted, "waited_s": 0.0})))
            return True
        if not req.warmup and not self.limiter.can_insert(req.episodes.n_episodes):
            return False
        if self.store is not None and not self.store.has_room(len(raw)):
            self.errors["disk_full"] += 1
            bus.reply_error(query, error_reply(
                "disk_full", f"the replay's data directory {self.data_dir} is full: the insert "
                "was not stored; send it again once there is room"))
            return True
        if self.store is not None:
            self.store.append_insert(raw)  # durable before the acknowledgement goes out
        self._apply_insert(req, raw)
        if not req.warmup:  # random actions: no policy to lag
            # against the learner's own version where its requests say it: with --publish-every
            # the critic here lags too; a resumed learner restarts lower, hence the floor
            newest = max(self.scorer.version, self.learner_version)
            self.lag_last = max(0, newest - req.version)
            self.lag_sum += self.lag_last
            self.lag_max = max(self.lag_max, self.lag_last)
        waited = time.monotonic() - since
        self.wait_s["insert"] += waited
        self.counts["warmup_inserts" if req.warmup else "inserts"] += 1
        self._acks.append((query, encode("insert_ok", {
            "stored": req.episodes.n_episodes, "duplicate": False, "seq": req.seq,
            "total_episodes": self.limiter.inserted, "waited_s": waited})))
        return True

    def _flush_acks(self) -> None:
        """Group commit: one fsync for every insert handled since the last flush, then acks."""
        if not self._acks:
            return
        if self.store is not None:
            self.store.sync()
        for query, payload in self._acks:
            bus.reply(query, payload)
        self._acks.clear()

    def _park(self, kind: str, query: zenoh.Query, req: Any, since: float) -> None:
        if not self.parking.park(Parked(kind, query, req, since)):
            self.counts[f"busy_{kind}"] += 1
            bus.reply(query, encode("busy", {"waited_s": 0.0}))

    def _reply_after_sync(self, query: zenoh.Query, payload: bytes) -> None:
        if self.store is not None:
            self._acks.append((query, payload))  # after the fsync of this batch (_flush_acks)
        else:
            bus.reply(query, payload)

    def _try_sample(self, query: zenoh.Query, req: SampleRequest, since: float) -> bool:
        if not self.limiter.can_sample() or self._round_pending():
            return False
        if self.stage is None:  # asynchronous: the refills owed since the last, as one
            self.core.refill_all_due(self.scorer)
        if self.core.her.size == 0:
            return False
        batch = self.core.sample(req.heads, req.batch_size)
        if req.version >= 0:
            self.learner_version = req.version
        self.limiter.sample()
        if req.learner not in self.samples_by_learner and self.samples_by_learner:
            log.warning("learner %r samples too, besides %s: two learners share this replay's "
                        "rate limiter (one run name for two runs?)", req.learner,
                        ", ".join(map(repr, self.samples_by_learner)))
        if req.learner in self.samples_by_learner or len(self.samples_by_learner) < 64:
            self.samples_by_learner[req.learner] += 1  # bounded: ids come from the wire
        if self.store is not None:  # the limiter's sample count survives a crash too
            self.store.append_sampled()
        waited = time.monotonic() - since
        self.wait_s["sample"] += waited
        info = {**self.core.info(), "waited_s": waited, "sampled": self.limiter.sampled,
                "critic_version": self.scorer.version}
        norm = encode_norm(self.core.o_stats.state_dict(), self.core.g_stats.state_dict())
        self._reply_after_sync(query, encode_batch(batch, norm, info))
        return True

    def stats(self, digest: bool = False, norm: bool = False) -> dict[str, Any]:
        rel, orig = self.core.her.variance_by_origin()
        extra: dict[str, Any] = {"original_digest": self.digest()} if digest else {}
        if norm:  # the learner's first weights act under the warm-up's statistics
            extra["norm"] = encode_norm(self.core.o_stats.state_dict(),
                                        self.core.g_stats.state_dict())
        return {**extra,
            "restored_checkpoint_episodes": self.restored["checkpoint_episodes"],
            "restored_log_episodes": self.restored["log_episodes"],
            "restored_log_samples": self.restored["log_samples"],
            **(self.store.stats() if self.store is not None else
               {"log_bytes": 0, "log_damage": 0, "log_damaged_bytes": 0}),
            "inserted_episodes": self.limiter.inserted, "sampled_batches": self.limiter.sampled,
            "warmup_episodes": self.admission.warmup_inserted,
            "warmup_stored": self.core.warmup_inserted,
            "warmup_quota": self.admission.warmup_quota, "lockstep": self.stage is not None,
            "original_episodes": self.core.original.size,
            "original_transitions": self.core.original.n_transitions,
            "her_size": self.core.her.size, "critic_version": self.scorer.version,
            "parked": len(self.parking), "busy_inserts": self.counts["busy_insert"],
            "busy_samples": self.counts["busy_sample"], "inbox_dropped": self.inbox.dropped,
            "errors": dict(self.errors),
            "errors_total": sum(self.errors.values()), "duplicate_inserts":
            self.counts["duplicate_inserts"], "insert_wait_s": float(self.wait_s["insert"]),
            "sample_wait_s": float(self.wait_s["sample"]), "her_variance_relabeled": rel,
            "her_variance_original": orig, "inserts_by_actor": dict(self.inserts_by_actor),
            "policy_lag_last": self.lag_last, "policy_lag_max": self.lag_max,
            "policy_lag_mean": self.lag_sum / max(1, self.counts["inserts"]),
            "samples_by_learner": dict(self.samples_by_learner),
        }

    def _handle(self, name: str, item: Any) -> None:
        now = time.monotonic()
        if isinstance(item, bus.OversizedQuery):  # refused before its payload was copied
            return self._fault(item, ProtocolError("too_large", f"message of {item.nbytes} "
                                                   "bytes exceeds the limit"), f"{name} request")
        if name == "stats":
            raw = bus.query_payload(item)
            try:
                asked = decode(raw, "stats") if raw else {}
            except ProtocolError as exc:
                return self._fault(item, exc, "stats request")
            bus.reply(item, encode("stats", self.stats(bool(asked.get("digest")),
                                                       bool(asked.get("norm")))))
        elif name == "insert":
            raw = bus.query_payload(item)
            try:
                req = decode_insert(raw, self.spec, self.cfg.agent.heads,
                                    self.cfg.cycle_episodes())
                sender = str(bus.query_key(item)).rsplit("/", 1)[-1]
                if req.actor != sender:  # the key names the sender, never the payload alone
                    raise ProtocolError("bad_field", f"actor {req.actor!r} inserts on the key "
                                        f"of actor {sender!r}")
            except ProtocolError as exc:
                return self._fault(item, exc, "insert")
            if not self._try_insert(item, (req, raw), now):
                self._park("insert", item, (req, raw), now)
        elif name == "sample":
            try:
                sreq = decode_sample_request(bus.query_payload(item), self.cfg.agent.heads)
            except ProtocolError as exc:
                return self._fault(item, exc, "sample request")
            if not self._try_sample(item, sreq, now):
                self._park("sample", item, sreq, now)
        elif name == "critic":
            try:
                self.critic.offer(item)
            except ProtocolError as exc:
                return self._fault(None, exc, "critic weights")
            if self.stage is not None:
                self._store_rounds()  # a refill may have waited for this critic
        elif name == "control":
            try:
                if decode_control(item) == "stop":
                    log.info("stop requested on the bus")
                    self.stopped.set()
            except ProtocolError as exc:
                self._fault(None, exc, "control message")

    def _retry_parked(self) -> None:
        """Serve what the limiter now allows; answer 'busy' to what waited too long."""
        def serve(p: Parked) -> bool:
            return (self._try_insert(p.query, p.req, p.since) if p.kind == "insert"
                    else self._try_sample(p.query, p.req, p.since))

        for p in self.parking.retry(serve):
            self.counts[f"busy_{p.kind}"] += 1
            bus.reply(p.query, encode("busy", {"waited_s": time.monotonic() - p.since}))

    def fetch_critic(self) -> None:
        """Late start: ask the learner's queryable for the current critic (if it is up)."""
        if not self.critic.fetch():
            log.info("no learner yet; scoring with a random critic until its weights arrive")

    def serve(self, stop: threading.Event) -> None:
        log.info("replay serving %s (K=%d, B_o %d episodes, B_h %d, tolerance %s cycles; %s)",
                 self.keys.root, self.cfg.agent.heads, self.core.original.capacity,
                 self.core.her.capacity, self.limiter.tolerance, memory.summary(self.cfg,
                                                                               self.spec))
        self.fetch_critic()
        next_stats = time.monotonic() + self.stats_every_s
        next_checkpoint = time.monotonic() + self.checkpoint_s
        next_fetch = time.monotonic() + 2.0
        while not (stop.is_set() or self.stopped.is_set()):
            item = self.inbox.get(timeout=0.05)
            handled = 0
            while item is not None:  # a batch of requests, then one fsync for their inserts
                self._safe_handle(item)
                handled += 1
                # a minibatch ends the batch: its reply waits for this fsync, not for 63 more
                # inserts
                item = self.inbox.get(0.0) if handled < 64 and item[0] != "sample" else None
            if self._awaits_critic() and time.monotonic() >= next_fetch:
                # a lock-step refill waits for a critic whose publication this replay missed
                # (it started, or restarted, after it): ask the learner for its latest
                self.fetch_critic()
                self._store_rounds()
                next_fetch = time.monotonic() + 2.0
            if len(self.parking):
                self._retry_parked()
            self._flush_acks()
            if self.store is not None and time.monotonic() >= next_checkpoint:
                self.checkpoint()
                next_checkpoint = time.monotonic() + self.checkpoint_s
            if time.monotonic() >= next_stats:
                self.metrics_pub.put(encode_metrics("replay", "stats", {
                    k: v for k, v in self.stats().items()
                    if isinstance(v, int | float) and not isinstance(v, bool)}))
                next_stats = time.monotonic() + self.stats_every_s

    def _safe_handle(self, item: tuple[str, Any]) -> None:
        try:
            self._handle(*item)
        except Exception as exc:  # one bad request must never take the replay down
            log.exception("error while handling %s", item[0])
            self.errors["internal"] += 1
            if isinstance(item[1], zenoh.Query | bus.OversizedQuery):
                bus.reply_error(item[1], error_reply("internal", repr(exc)[:500]))

    # -- durability ---------------------------------------------------------------------------

    def digest(self) -> str:
        """SHA-256 over the stored episodes, oldest first (tests compare it with what they sent)."""
        b = self.core.original
        h = hashlib.sha256()
        for i in range(b.size):
            slot = (b.next - b.size + i) % b.capacity
            for arr in (b.o, b.ag, b.g, b.u):
                h.update(np.ascontiguousarray(arr[slot]).tobytes())
        return h.hexdigest()

    def checkpoint(self) -> None:
        """Snapshot everything; the log restarts in a new segment and older ones go."""
        if self.store is None:
            return
        t0 = time.monotonic()
        self._flush_acks()
        size = self.store.checkpoint(lambda: {
            "core": self.core.state_dict(), "limiter": self.limiter.state_dict(),
            **self.admission.state_dict(), "inserts_by_actor": dict(self.inserts_by_actor),
            # --sync: acknowledged inserts of an incomplete round, stored on restore
            "staged": {str(i): np.frombuffer(raw, np.uint8) for i, (_, raw) in
                       enumerate(self.stage.items() if self.stage is not None else [])}})
        if size is not None:
            log.info("checkpoint: %d episodes, %.1f MB in %.2f s", self.core.original.size,
                     size / 1e6, time.monotonic() - t0)

    def _restage(self, staged: dict[str, Any]) -> None:
        """The checkpoint's inserts of an incomplete lock-step round: counted already, so they
        are held (or, for a replay that is not lock-step now, stored) without counting."""
        if staged and self.stage is None:
            log.warning("the checkpoint holds %d inserts of an incomplete lock-step round; "
                        "this replay is not lock-step: storing them now", len(staged))
        for i in sorted(staged, key=int):
            raw = bytes(staged[i])
            try:
                req = decode_insert(raw, self.spec, self.cfg.agent.heads,
                                    self.cfg.cycle_episodes())
            except ProtocolError as exc:
                raise self.store.unreadable(exc) from None  # type: ignore[union-attr]
            if self.stage is None:
                self.core.insert(req.episodes, warmup=req.warmup)
            else:
                self.stage.add(req.heads, req.episodes, req.warmup, (req, raw))

    def _restore(self) -> None:
        assert self.store is not None
        state, pos = self.store.load_checkpoint()
        if state is not None:
            try:  # any field missing or out of shape: one clear error, no traceback
                self.core.load_state_dict(state["core"])
                self.limiter.load_state_dict(state["limiter"])
                self.admission.load_state_dict(state)
                self.inserts_by_actor = Counter({str(a): int(n) for a, n in
                                                 state["inserts_by_actor"].items()})
                if "inserted" not in state["core"]:  # a snapshot from before the core counted
                    self.core.inserted = self.limiter.inserted
                    self.core.refill_due = float(state.get("refill_due", 0.0))
            except (KeyError, ValueError, TypeError, AttributeError) as exc:
                raise self.store.unreadable(exc) from None
            self.restored["checkpoint_episodes"] = self.core.original.size
            self._restage(state.get("staged", {}))
        replayed = 0
        self._restoring = True  # refills due in the log are made with the critic there is
        if self.stage is not None:
            self._store_rounds()
        for where, payload in self.store.records_from(pos):
            if payload == SAMPLED_RECORD:
                self.limiter.sample()
                self.restored["log_samples"] += 1
                continue
            try:
                req = decode_insert(payload, self.spec, self.cfg.agent.heads,
                                    self.cfg.cycle_episodes())
            except ProtocolError as exc:  # its CRC holds: written so, not damaged
                raise ValueError(
                    f"episode log {self.store.describe(where)}: a record that is not an insert "
                    f"this replay takes ({exc.code}: {exc}); written by another program or "
                    "for another configuration? move the data directory away to start "
                    "afresh") from None
            self._apply_insert(req, payload)
            replayed += req.episodes.n_episodes
        self._restoring = False
        self.restored["log_episodes"] = replayed
        if state is not None or replayed:
            log.info("restored %d episodes from the checkpoint and %d from the log (%d inserted "
                     "in all)", self.restored["checkpoint_episodes"], replayed,
                     self.limiter.inserted)

    def close(self) -> None:
        self._flush_acks()
        for p in self.parking.drain():
            bus.reply(p.query, encode("busy", {"waited_s": 0.0}))
        if self.store is not None:
            self.checkpoint()
            self.store.close()
        self.inbox.close()
        bus.undeclare_all([self.metrics_pub, self.token])
