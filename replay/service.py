"""The replay server on the bus: decode -> `Replay` (the rules, bus-free) -> durability -> reply.

One thread owns all state. Zenoh callbacks only enqueue; requests that the rate limiter holds
back are parked (`admission.Parking`) and retried after every change, and answered 'busy' after
`park_s` so the client asks again (its query never times out while it is merely being held
back). Which inserts are stored is `admission`'s; what is kept on disk, with a data directory,
is `durability`'s: every accepted insert is in the episode log, fsynced before it is
acknowledged, and a restart restores everything acknowledged, even after SIGKILL.
"""

from __future__ import annotations

import json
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
    encode_insert,
    encode_metrics,
    encode_norm,
    insert_bytes_bound,
    weights_bytes_bound,
)
from bher.common.bus.weights import WeightsFollower
from bher.common.config import memory
from bher.common.config.settings import TrainConfig
from bher.common.envs.registry import RewardFn
from bher.common.process import ThreadUsage, shorten_switch_interval, trim_heap
from bher.common.types import EnvSpec
from bher.replay import faults
from bher.replay.admission import Parked, Parking
from bher.replay.durability import SAMPLED_RECORD, Durability
from bher.replay.her_buffer import HERBuffer
from bher.replay.replay import Admit, Replay
from bher.replay.syncer import Syncer

log = logging.getLogger("bher.replay")

TURN_S = 0.01
"""A turn of the serve loop handles requests for at most this long (and at most 64 of them),
and retries parked ones for at most this long, before its fsync and replies: 64 HandReach
inserts on busy cores took 100 ms, which every acknowledgement of the turn waited for."""

SAMPLE_BATCH_S = 0.002
"""The longest a minibatch's reply waits for more requests to share its fsync."""


class ReplayService:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn,
                 session: zenoh.Session, keys: Keys, *, tolerance: float, ident: str = "0",
                 park_s: float = 2.0, device: str = "cpu", stats_every_s: float = 5.0,
                 data_dir: Path | None = None, checkpoint_s: float = 60.0,
                 max_parked: int = 4096, min_free_bytes: int = 16 << 20,
                 segment_bytes: int = 64 << 20, scorer_workers: int = 1,
                 strict: bool = False) -> None:
        self.cfg, self.spec, self.keys, self.session = cfg, spec, keys, session
        # asynchronous refills are scored beside the serve thread; the last scorer thread to
        # finish wakes the serve loop, which swaps the new B_h in and serves what waited for it
        self.inbox = bus.Inbox(session)
        self.replay = Replay(cfg, spec, reward_fn, tolerance=tolerance, device=device,
                             scorer_workers=scorer_workers, on_scored=self.inbox.wake)
        if self.replay.refiller is not None:
            # the scorer threads hold the GIL between their kernels; each time the serve thread
            # takes it back (after every reply, fsync, Zenoh call) it would wait up to Python's
            # 5 ms switch interval: a turn of 64 requests could wait hundreds of ms
            shorten_switch_interval()
        self.core, self.scorer, self.limiter = (self.replay.core, self.replay.scorer,
                                                self.replay.limiter)
        # the critic comes without statistics: the scorer normalizes with the replay's own
        self.critic = WeightsFollower(session, keys.critic_weights, "critic",
                                      self.scorer.critic.state_dict(), {},
                                      lambda w: self.replay.offer_critic(w.params, w.version))
        self.stats_every_s = stats_every_s
        self.errors: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.wait_s: Counter[str] = Counter()
        self.parking = Parking(max_parked, park_s)
        self._acks: list[tuple[zenoh.Query, bytes]] = []  # sent once the log is synced
        self.stopped = threading.Event()
        self.data_dir, self.checkpoint_s = data_dir, checkpoint_s
        self._checkpoint_episodes = 0
        self.stall_max_s = 0.0
        self.stall_parts: dict[str, float] = {}  # the longest turn's phases, ms
        self.store: Durability | None = None
        self.restored = {"checkpoint_episodes": 0, "log_episodes": 0, "log_samples": 0}
        if data_dir is not None:
            faults.arm()  # test-only: unset in production
            self.store = Durability(Path(data_dir), min_free_bytes=min_free_bytes,
                                    segment_bytes=segment_bytes, strict=strict)
            try:
                self._restore()
            except BaseException:
                self.store.close()
                raise
        # the fsync of each turn's log records and then its replies, beside the serve loop
        self.syncer = (Syncer(self.store.sync_to, bus.reply) if self.store is not None
                       else None)
        # every key refuses, before copying it, a message bigger than a valid one can be
        small = bus.SMALL_MESSAGE_BYTES
        self.inbox.queryable("insert", keys.all_inserts,
                             insert_bytes_bound(spec, cfg.cycle_episodes()))
        # the learner (and an operator) before the actors: inserts can wait, the learner's
        # minibatch is what the whole run waits for
        self.inbox.queryable("sample", keys.sample, small, urgent=True)
        self.inbox.queryable("stats", keys.stats, small, urgent=True)
        self.inbox.subscriber("critic", keys.critic_weights, max_item_bytes=weights_bytes_bound(
            self.scorer.critic.state_dict(), {}), urgent=True)
        self.inbox.subscriber("control", keys.control, max_item_bytes=small, urgent=True)
        self.metrics_pub = bus.publisher(session, keys.metrics("replay"))
        self.token = session.liveliness().declare_token(keys.alive("replay", ident))

    # -- requests ---------------------------------------------------------------------------

    def _fault(self, query: zenoh.Query | None, exc: ProtocolError, what: str) -> None:
        self.errors[exc.code] += 1
        log.warning("refused %s: %s (%s)", what, exc, exc.code)
        if query is not None:
            bus.reply_error(query, error_reply(exc.code, str(exc)))

    def _ack(self, query: zenoh.Query, req: InsertRequest, stored: int, duplicate: bool,
             waited: float) -> None:
        self._acks.append((query, encode("insert_ok", {
            "stored": stored, "duplicate": duplicate, "seq": req.seq,
            "total_episodes": self.limiter.inserted, "waited_s": waited})))

    def _try_insert(self, query: zenoh.Query, item: tuple[InsertRequest, bytes],
                    since: float) -> bool:
        req, raw = item
        verdict = self.replay.admit(req)
        if verdict is Admit.DUPLICATE:  # a resend
            self.counts["duplicate_inserts"] += 1
            self._ack(query, req, 0, True, 0.0)
            return True
        if verdict is Admit.BEYOND_WARMUP:  # the run's warm-up is complete: not stored
            self.counts["warmup_beyond_quota"] += 1
            self._ack(query, req, 0, False, 0.0)
            return True
        if verdict is Admit.LATER:
            return False
        if self.store is not None and not self.store.has_room(len(raw)):
            self.errors["disk_full"] += 1
            bus.reply_error(query, error_reply(
                "disk_full", f"the replay's data directory {self.data_dir} is full: the insert "
                "was not stored; send it again once there is room"))
            return True
        if self.store is not None:
            self.store.append_insert(raw)  # durable before the acknowledgement goes out
        self.replay.store(req)
        waited = time.monotonic() - since
        self.wait_s["insert"] += waited
        self.counts["warmup_inserts" if req.warmup else "inserts"] += 1
        self._ack(query, req, req.episodes.n_episodes, False, waited)
        return True

    def _flush_acks(self) -> None:
        """Group commit: one fsync for every insert and minibatch handled since the last
        flush, then their replies; both in the syncer's thread (replay/syncer.py), the serve
        loop going on meanwhile."""
        if not self._acks:
            return
        if self.store is not None and self.syncer is not None:
            self.syncer.submit(self.store.flushed(), self._acks)
            self._acks = []
            return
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
        drawn = self.replay.sample(req.heads, req.batch_size, learner=req.learner,
                                   version=req.version)
        if drawn is None:
            return False
        batch, info = drawn
        if self.store is not None:  # the limiter's sample count survives a crash too
            self.store.append_sampled()
        waited = time.monotonic() - since
        self.wait_s["sample"] += waited
        o, g = self.replay.norm_state()
        # one way and only when they changed: the learner said which statistics it holds
        norm = None if int(o["count"]) == req.norm_count else encode_norm(o, g)
        self._reply_after_sync(query, encode_batch(batch, norm, {**info, "waited_s": waited}))
        return True

    def stats(self, norm: bool = False) -> dict[str, Any]:
        extra: dict[str, Any] = {}
        if norm:  # the learner's first weights act under the warm-up's statistics
            extra["norm"] = encode_norm(*self.replay.norm_state())
        return {**extra,
            "restored_checkpoint_episodes": self.restored["checkpoint_episodes"],
            "restored_log_episodes": self.restored["log_episodes"],
            "restored_log_samples": self.restored["log_samples"],
            **(self.store.stats() if self.store is not None else
               {"log_bytes": 0, "log_damage": 0, "log_damaged_bytes": 0}),
            **self.replay.stats(),
            "parked": len(self.parking), "busy_inserts": self.counts["busy_insert"],
            "busy_samples": self.counts["busy_sample"], "inbox_dropped": self.inbox.dropped,
            "errors": dict(self.errors),
            "errors_total": sum(self.errors.values()), "duplicate_inserts":
            self.counts["duplicate_inserts"], "insert_wait_s": float(self.wait_s["insert"]),
            "sample_wait_s": float(self.wait_s["sample"]),
            "serve_stall_max_s": self.stall_max_s, "serve_stall_parts_ms": self.stall_parts,
            "checkpoint_stall_s": self.counts["checkpoint_stall_us"] / 1e6,
            "log_syncs": self.syncer.syncs if self.syncer is not None else 0,
            "log_sync_s_max": self.syncer.sync_s_max if self.syncer is not None else 0.0,
        }

    def _handle(self, name: str, item: Any) -> None:
        now = time.monotonic()
        if name == bus.WAKE:  # a refill is scored: `serve` pushes it
            return None
        if isinstance(item, bus.OversizedQuery):  # refused before its payload was copied
            return self._fault(item, ProtocolError("too_large", f"message of {item.nbytes} "
                                                   "bytes exceeds the limit"), f"{name} request")
        if name == "stats":
            raw = bus.query_payload(item)
            try:
                asked = decode(raw, "stats") if raw else {}
            except ProtocolError as exc:
                return self._fault(item, exc, "stats request")
            bus.reply(item, encode("stats", self.stats(norm=bool(asked.get("norm")))))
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
            # minibatches go out in the order they were asked for (a learner with several
            # requests in flight takes them in that order): none overtakes a parked one
            if self.parking.holds("sample") or not self._try_sample(item, sreq, now):
                self._park("sample", item, sreq, now)
        elif name == "critic":
            try:
                self.critic.offer(item)
            except ProtocolError as exc:  # taken: Replay.offer_critic (a refill may wait)
                return self._fault(None, exc, "critic weights")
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

        for p in self.parking.retry(serve, deadline=time.monotonic() + TURN_S):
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
            # a refill being drawn in slices: one slice per turn of the loop, no idle wait
            # (and parked requests whose retry stopped at its deadline: no idle wait either)
            item = self.inbox.get(
                timeout=0.0 if self.replay.drawing or self.parking.cut_short else 0.05)
            busy_from = time.monotonic()  # the serve thread's work, not its wait, from here
            usage_from = ThreadUsage.now()
            turn: dict[str, float] = {}  # its phases, for the longest turn's breakdown
            handled, first_sample = 0, 0.0
            # a batch of requests, then one fsync for all their log records (inserts and
            # minibatches alike: a learner with several requests in flight gets them under
            # one fsync); a minibatch waits at most SAMPLE_BATCH_S for the batch to close
            slowest = (0.0, "")  # the turn's slowest request: (seconds, its kind)
            while item is not None:
                t_item = time.monotonic()
                self._safe_handle(item)
                now = time.monotonic()
                slowest = max(slowest, (now - t_item, item[0]))
                handled += 1
                if item[0] == "sample" and not first_sample:
                    first_sample = now
                full = handled >= 64 or now - busy_from > TURN_S or (
                    first_sample and now - first_sample > SAMPLE_BATCH_S)
                item = None if full else self.inbox.get(0.0)
            mark = _Marks(turn, busy_from)
            mark("requests")
            if self.replay.awaits_critic() and time.monotonic() >= next_fetch:
                # a lock-step refill waits for a critic whose publication this replay missed
                # (it started, or restarted, after it): ask the learner for its latest
                self.fetch_critic()
                next_fetch = time.monotonic() + 2.0
            # the next slice of a refill under way; one the scorers finished goes in whole
            self.replay.poll()
            mark("refill")
            if len(self.parking):
                self._retry_parked()
            mark("parked")
            self._flush_acks()
            mark("replies handed to the syncer")
            if self.syncer is not None and self.syncer.error is not None:
                raise self.syncer.error  # the log cannot be made durable: nothing is answered
            if self.store is not None:
                self._finished_checkpoint(self.store.finish_checkpoint())
                if time.monotonic() >= next_checkpoint:
                    self.checkpoint()
                    next_checkpoint = time.monotonic() + self.checkpoint_s
            mark("checkpoint")
            if time.monotonic() >= next_stats:
                trim_heap()  # freed temporaries back to the system: RSS as the formula says
                self.metrics_pub.put(encode_metrics("replay", "stats", {
                    k: v for k, v in self.stats().items()
                    if isinstance(v, int | float) and not isinstance(v, bool)}))
                next_stats = time.monotonic() + self.stats_every_s
            mark("stats")
            # the longest the serve thread went without taking a request: its worst stall
            took = time.monotonic() - busy_from
            if took > self.stall_max_s:
                self.stall_max_s = took
                self.stall_parts = {k: round(v * 1e3, 1) for k, v in turn.items() if v > 5e-4}
                self.stall_parts["requests handled"] = handled
                if slowest[1]:
                    self.stall_parts[f"slowest request ({slowest[1]})"] = round(
                        slowest[0] * 1e3, 1)
                # of it, the thread's own CPU; the rest it waited: for the disk or the GIL
                # (voluntary switches) or for a core (preemptions)
                self.stall_parts.update(ThreadUsage.now().since(usage_from))
        # what an operator checks after a run (and the multi-host test: no acknowledged insert
        # lost): the episodes stored from each actor, warm-up included
        log.info("replay stops: episodes stored by actor %s",
                 json.dumps(dict(sorted(self.replay.inserts_by_actor.items()))))

    def _safe_handle(self, item: tuple[str, Any]) -> None:
        try:
            self._handle(*item)
        except Exception as exc:  # one bad request must never take the replay down
            log.exception("error while handling %s", item[0])
            self.errors["internal"] += 1
            if isinstance(item[1], zenoh.Query | bus.OversizedQuery):
                bus.reply_error(item[1], error_reply("internal", repr(exc)[:500]))

    # -- durability ---------------------------------------------------------------------------

    def _state(self) -> dict[str, Any]:
        return {**self.replay.state_dict(),
                # --sync: acknowledged inserts of an incomplete round, stored on restore
                "staged": {str(i): np.frombuffer(encode_insert(
                    r.actor, r.instance, r.seq, r.heads, r.episodes, r.version, r.warmup),
                    np.uint8) for i, r in enumerate(self.replay.staged())}}

    def checkpoint(self, background: bool = True) -> None:
        """Snapshot everything; the log restarts in a new segment and older ones go once it is
        written. In the `background` the file is written by a thread of its own (the serve
        loop goes on: `Durability.begin_checkpoint`); else here (at shutdown)."""
        if self.store is None:
            return
        t0 = time.monotonic()
        self._flush_acks()
        if not background:
            self._finished_checkpoint(self.store.finish_checkpoint(wait=True))
            size = self.store.checkpoint(self._state)
            if size is not None:
                log.info("checkpoint: %d episodes, %.1f MB in %.2f s", self.core.original.size,
                         size / 1e6, time.monotonic() - t0)
            return
        state = _detached(self._state())
        if self.store.begin_checkpoint(state):
            self.counts["checkpoint_stall_us"] = max(
                self.counts["checkpoint_stall_us"], int((time.monotonic() - t0) * 1e6))
            self._checkpoint_episodes = self.core.original.size

    def _finished_checkpoint(self, done: tuple[int, float] | None) -> None:
        if done is not None:
            log.info("checkpoint: %d episodes, %.1f MB in %.2f s (written beside the serve "
                     "thread)", self._checkpoint_episodes, done[0] / 1e6, done[1])

    def _restage(self, staged: dict[str, Any]) -> None:
        """The checkpoint's inserts of an incomplete lock-step round: counted already, so they
        are held (or, for a replay that is not lock-step now, stored) without counting."""
        if staged and not self.replay.lockstep:
            log.warning("the checkpoint holds %d inserts of an incomplete lock-step round; "
                        "this replay is not lock-step: storing them now", len(staged))
        for i in sorted(staged, key=int):
            raw = bytes(staged[i])
            try:
                req = decode_insert(raw, self.spec, self.cfg.agent.heads,
                                    self.cfg.cycle_episodes())
            except ProtocolError as exc:
                raise self.store.unreadable(exc) from None  # type: ignore[union-attr]
            self.replay.restage(req)

    def _restore(self) -> None:
        assert self.store is not None
        state, pos = self.store.load_checkpoint()
        if state is not None:
            try:  # any field missing or out of shape: one clear error, no traceback
                self.replay.load_state_dict(state)
                if "inserted" not in state["core"]:  # a snapshot from before the core counted
                    self.core.inserted = self.limiter.inserted
                    self.core.refill_due = float(state.get("refill_due", 0.0))
            except (KeyError, ValueError, TypeError, AttributeError) as exc:
                raise self.store.unreadable(exc) from None
            self.restored["checkpoint_episodes"] = self.core.original.size
            self._restage(state.get("staged", {}))
        replayed = 0
        self.replay.begin_restore()  # refills due in the log: with the critic there is
        unanswered = 0
        answered_end = self.store.log.answered_end
        for where, payload in self.store.records_from(pos):
            if payload == SAMPLED_RECORD:
                if answered_end is not None and where >= answered_end:
                    # written, never synced, so its batch never went out: not drawn for the
                    # learner, which asks for it again
                    unanswered += 1
                    continue
                self.replay.replayed_sample()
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
            self.replay.store(req)
            replayed += req.episodes.n_episodes
        self.replay.end_restore()  # lock-step: B_h waits for its critic, asked for at serve
        if unanswered:
            log.info("%d minibatches logged after the last fsync were never answered: not "
                     "counted", unanswered)
        self.restored["log_episodes"] = replayed
        if state is not None or replayed:
            log.info("restored %d episodes from the checkpoint and %d from the log (%d inserted "
                     "in all)", self.restored["checkpoint_episodes"], replayed,
                     self.limiter.inserted)

    def close(self) -> None:
        self.replay.close()
        self._flush_acks()
        for p in self.parking.drain():
            bus.reply(p.query, encode("busy", {"waited_s": 0.0}))
        if self.store is not None:
            self.checkpoint(background=False)
            if self.syncer is not None:
                self.syncer.close()
            self.store.close()
        self.inbox.close()
        bus.undeclare_all([self.metrics_pub, self.token])


LIVE = ("core/original/o", "core/original/ag", "core/original/g", "core/original/u",
        *(f"core/her/{name}" for name in HERBuffer._ARRAYS))
"""Arrays the checkpoint's thread writes as they are: B_o's as they live
(`Durability.begin_checkpoint` says why that restores exactly) and B_h's, which are
copy-on-write once a state_dict has handed them out; every other array is copied first."""


def _detached(state: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in state.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out[key] = _detached(value, f"{name}/")
        elif isinstance(value, np.ndarray) and name not in LIVE:
            out[key] = value.copy()
        else:
            out[key] = value
    return out


class _Marks:
    """Times the phases of one turn of the serve loop into `turn` (name -> seconds)."""

    def __init__(self, turn: dict[str, float], start: float) -> None:
        self.turn, self.last = turn, start

    def __call__(self, name: str) -> None:
        now = time.monotonic()
        self.turn[name] = now - self.last
        self.last = now
