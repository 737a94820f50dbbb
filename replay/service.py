"""The replay server on the bus: a thin shell around ReplayCore, the rate limiter and the scorer.

One thread owns all state. Zenoh callbacks only enqueue; requests that the rate limiter holds
back are parked and retried after every change, and answered 'busy' after `park_s` so the
client asks again (its query never times out while it is merely being held back).

Durability (with a data directory): every accepted insert is appended to an episode log and the
log is fsynced once per batch of inserts *before* they are acknowledged; a checkpoint of B_o,
B_h, the rate limiter and the dedup table is written every `checkpoint_s` and at shutdown. On
start the replay loads the checkpoint and replays the log past it, so nothing acknowledged is
lost, even to SIGKILL.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
import zipfile
import zlib
from collections import Counter, deque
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
from bher.common.config.settings import TrainConfig
from bher.common.rundir import derived_seed
from bher.common.types import EnvSpec
from bher.replay import snapshot
from bher.replay.core import ReplayCore
from bher.replay.episode_log import EpisodeLog, LogPosition
from bher.replay.rate_limiter import RateLimiter
from bher.replay.relabel import RewardFn
from bher.replay.scorer import VarianceScorer

log = logging.getLogger("bher.replay")


MAX_DEDUP_ENTRIES = 4096
"""(actor, instance) pairs whose last sequence number is kept for deduplication; a restarted
actor is a new instance, so the table would otherwise grow with every restart."""

SAMPLED_RECORD = encode("sampled", {})
"""Episode-log record of one minibatch served: replayed on restart, it restores the rate
limiter's sample count exactly (the batch's contents are not needed again)."""


class ReplayServer:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn,
                 session: zenoh.Session, keys: Keys, *, tolerance: float, ident: str = "0",
                 park_s: float = 2.0, device: str = "cpu", stats_every_s: float = 5.0,
                 data_dir: Path | None = None, checkpoint_s: float = 60.0,
                 max_parked: int = 4096, min_free_bytes: int = 16 << 20) -> None:
        self.cfg, self.spec, self.keys, self.session = cfg, spec, keys, session
        rng = np.random.default_rng(derived_seed(cfg.seed, "replay"))
        self.core = ReplayCore(cfg, spec, reward_fn, rng)
        self.scorer = VarianceScorer(spec, cfg.agent, (self.core.o_stats, self.core.g_stats),
                                     device)
        self.critic = WeightsFollower(session, keys.critic_weights, "critic",
                                      self.scorer.critic.state_dict(),
                                      self.scorer.norm.state_dict(),
                                      lambda w: self.scorer.load(w.params, w.version))
        self.limiter = RateLimiter(cfg.cycle_episodes(), cfg.n_batches, tolerance)
        self.park_s, self.stats_every_s = park_s, stats_every_s
        self.errors: Counter[str] = Counter()
        self.counts: Counter[str] = Counter()
        self.wait_s: Counter[str] = Counter()
        self.last_seq: dict[tuple[str, str], int] = {}  # (actor, instance): last acknowledged
        self.inserts_by_actor: Counter[str] = Counter()
        # random_init episodes: stored outside the rate limiter's count, up to this run's share
        self.warmup_quota = cfg.warmup_rounds() * cfg.cycle_episodes()
        self.warmup_inserted = 0
        # cycles between the weights that played an episode and the critic that scored it
        self.lag_last = self.lag_sum = self.lag_max = 0
        self.samples_by_learner: Counter[str] = Counter()
        self.parked: deque[tuple[str, zenoh.Query, Any, float]] = deque()
        self.max_parked = max_parked
        self._acks: list[tuple[zenoh.Query, bytes]] = []  # sent once the log is synced
        self.stopped = threading.Event()
        self.data_dir, self.checkpoint_s = data_dir, checkpoint_s
        self.log: EpisodeLog | None = None
        self.restored = {"checkpoint_episodes": 0, "log_episodes": 0, "log_samples": 0}
        self.min_free_bytes = min_free_bytes
        self._disk_full = False
        if data_dir is not None:
            self.log = EpisodeLog(Path(data_dir) / "log")
            self._restore()
        # every key refuses, before copying it, a message bigger than a valid one can be
        small = bus.SMALL_MESSAGE_BYTES
        self.inbox = bus.Inbox(session)
        self.inbox.queryable("insert", keys.all_inserts,
                             insert_bytes_bound(spec, cfg.cycle_episodes()))
        self.inbox.queryable("sample", keys.sample, small)
        self.inbox.queryable("stats", keys.stats, small)
        self.inbox.subscriber("critic", keys.critic_weights, max_item_bytes=weights_bytes_bound(
            self.scorer.critic.state_dict(), self.scorer.norm.state_dict()))
        self.inbox.subscriber("control", keys.control, max_item_bytes=small)
        self.metrics_pub = bus.publisher(session, keys.metrics("replay"))
        self.token = session.liveliness().declare_token(keys.alive("replay", ident))

    # -- requests ---------------------------------------------------------------------------

    def _fault(self, query: zenoh.Query | None, exc: ProtocolError, what: str) -> None:
        self.errors[exc.code] += 1
        log.warning("refused %s: %s (%s)", what, exc, exc.code)
        if query is not None:
            bus.reply_error(query, error_reply(exc.code, str(exc)))

    def _apply_insert(self, req: InsertRequest) -> None:
        """Store an accepted insert (also when replaying the log after a restart)."""
        n = req.episodes.n_episodes
        # warm-up episodes owe B_h no refill and the learner no cycle (bher train's random_init)
        self.core.insert(req.episodes, refill_credit=not req.warmup)
        if req.warmup:
            self.warmup_inserted += n
        else:
            self.limiter.insert(n)
        self.inserts_by_actor[req.actor] += n
        key = (req.actor, req.instance)
        self.last_seq.pop(key, None)  # most recently inserting last: the oldest go first
        self.last_seq[key] = req.seq
        while len(self.last_seq) > MAX_DEDUP_ENTRIES:
            self.last_seq.pop(next(iter(self.last_seq)))
        self.core.refill_if_due(self.scorer)

    def _try_insert(self, query: zenoh.Query, item: tuple[InsertRequest, bytes],
                    since: float) -> bool:
        req, raw = item
        if req.seq <= self.last_seq.get((req.actor, req.instance), -1):  # a resend
            self.counts["duplicate_inserts"] += 1
            self._acks.append((query, encode("insert_ok", {
                "stored": 0, "duplicate": True, "seq": req.seq,
                "total_episodes": self.limiter.inserted, "waited_s": 0.0})))
            return True
        if req.warmup and self.warmup_inserted + req.episodes.n_episodes > self.warmup_quota:
            # the run's warm-up is complete (e.g. a restarted actor plays it again): not stored
            self.counts["warmup_beyond_quota"] += 1
            self._acks.append((query, encode("insert_ok", {
                "stored": 0, "duplicate": False, "seq": req.seq,
                "total_episodes": self.limiter.inserted, "waited_s": 0.0})))
            return True
        if not req.warmup and not self.limiter.can_insert(req.episodes.n_episodes):
            return False
        if self.log is not None and not self._disk_room(len(raw)):
            self.errors["disk_full"] += 1
            bus.reply_error(query, error_reply(
                "disk_full", f"the replay's data directory {self.data_dir} is full: the insert "
                "was not stored; send it again once there is room"))
            return True
        if self.log is not None:
            self.log.append(raw)  # durable before the acknowledgement goes out
        self._apply_insert(req)
        if not req.warmup:  # random actions: no policy to lag
            self.lag_last = max(0, self.scorer.version - req.version)  # a resumed learner: lower
            self.lag_sum += self.lag_last
            self.lag_max = max(self.lag_max, self.lag_last)
        waited = time.monotonic() - since
        self.wait_s["insert"] += waited
        self.counts["warmup_inserts" if req.warmup else "inserts"] += 1
        self._acks.append((query, encode("insert_ok", {
            "stored": req.episodes.n_episodes, "duplicate": False, "seq": req.seq,
            "total_episodes": self.limiter.inserted, "waited_s": waited})))
        return True

    def _disk_room(self, n_bytes: int) -> bool:
        """Room on the data directory's disk for n_bytes more of log, with a reserve: inserts
        are refused (not crashed on) while the disk is full, and taken again after."""
        st = os.statvfs(self.data_dir)  # type: ignore[arg-type]
        ok = st.f_bavail * st.f_frsize >= n_bytes + self.min_free_bytes
        if ok == self._disk_full:  # a change: say it once
            self._disk_full = not ok
            (log.error if not ok else log.info)(
                "data directory %s: %s", self.data_dir,
                "disk full, refusing inserts (samples are still served)" if not ok
                else "room again, taking inserts")
        return ok

    def _flush_acks(self) -> None:
        """Group commit: one fsync for every insert handled since the last flush, then acks."""
        if not self._acks:
            return
        if self.log is not None:
            self.log.sync()
        for query, payload in self._acks:
            bus.reply(query, payload)
        self._acks.clear()

    def _park(self, kind: str, query: zenoh.Query, req: Any, since: float) -> None:
        if len(self.parked) >= self.max_parked:  # bounded: a flood cannot grow memory
            self.counts[f"busy_{kind}"] += 1
            bus.reply(query, encode("busy", {"waited_s": 0.0}))
        else:
            self.parked.append((kind, query, req, since))

    def _reply_after_sync(self, query: zenoh.Query, payload: bytes) -> None:
        if self.log is not None:
            self._acks.append((query, payload))  # after the fsync of this batch (_flush_acks)
        else:
            bus.reply(query, payload)

    def _try_sample(self, query: zenoh.Query, req: SampleRequest, since: float) -> bool:
        if not self.limiter.can_sample() or self.core.her.size == 0:
            return False
        batch = self.core.sample(req.heads, req.batch_size)
        self.limiter.sample()
        if req.learner not in self.samples_by_learner and self.samples_by_learner:
            log.warning("learner %r samples too, besides %s: two learners share this replay's "
                        "rate limiter (one run name for two runs?)", req.learner,
                        ", ".join(map(repr, self.samples_by_learner)))
        if req.learner in self.samples_by_learner or len(self.samples_by_learner) < 64:
            self.samples_by_learner[req.learner] += 1  # bounded: ids come from the wire
        if self.log is not None:  # the limiter's sample count survives a crash too
            self.log.append(SAMPLED_RECORD)
        waited = time.monotonic() - since
        self.wait_s["sample"] += waited
        info = {**self.core.info(), "waited_s": waited, "sampled": self.limiter.sampled,
                "critic_version": self.scorer.version}
        norm = encode_norm(self.core.o_stats.state_dict(), self.core.g_stats.state_dict())
        self._reply_after_sync(query, encode_batch(batch, norm, info))
        return True

    def stats(self, digest: bool = False) -> dict[str, Any]:
        rel, orig = self.core.her.variance_by_origin()
        extra: dict[str, Any] = {"original_digest": self.digest()} if digest else {}
        return {**extra,
            "restored_checkpoint_episodes": self.restored["checkpoint_episodes"],
            "restored_log_episodes": self.restored["log_episodes"],
            "restored_log_samples": self.restored["log_samples"],
            "log_bytes": self.log.size_bytes() if self.log is not None else 0,
            "inserted_episodes": self.limiter.inserted, "sampled_batches": self.limiter.sampled,
            "warmup_episodes": self.warmup_inserted,
            "original_episodes": self.core.original.size,
            "original_transitions": self.core.original.n_transitions,
            "her_size": self.core.her.size, "critic_version": self.scorer.version,
            "parked": len(self.parked), "busy_inserts": self.counts["busy_insert"],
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
                want_digest = bool(raw) and bool(decode(raw, "stats").get("digest"))
            except ProtocolError as exc:
                return self._fault(item, exc, "stats request")
            bus.reply(item, encode("stats", self.stats(want_digest)))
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
        while not (stop.is_set() or self.stopped.is_set()):
            item = self.inbox.get(timeout=0.05)
            handled = 0
            while item is not None:  # a batch of requests, then one fsync for their inserts
                self._safe_handle(item)
                handled += 1
                item = self.inbox.get(0.0) if handled < 64 else None
            if self.parked:
                self._retry_parked()
            self._flush_acks()
            if self.log is not None and time.monotonic() >= next_checkpoint:
                self.checkpoint()
                next_checkpoint = time.monotonic() + self.checkpoint_s
            if time.monotonic() >= next_stats:
                self.metrics_pub.put(encode_metrics("replay", "stats", {
                    k: v for k, v in self.stats().items() if isinstance(v, int | float)}))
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
        if self.log is None:
            return
        t0 = time.monotonic()
        self._flush_acks()
        self.log.sync()
        self.log._rotate()
        pos = self.log.position()
        state = {"core": self.core.state_dict(), "limiter": self.limiter.state_dict(),
                 "last_seq": [[a, i, s] for (a, i), s in self.last_seq.items()],
                 "inserts_by_actor": dict(self.inserts_by_actor),
                 "warmup_inserted": self.warmup_inserted,
                 "log_segment": pos.segment,
                 "log_offset": pos.offset}
        try:
            size = snapshot.save(Path(self.data_dir) / "replay.npz", state)  # type: ignore[arg-type]
        except OSError as exc:  # e.g. a full disk: the log still holds every acknowledged insert
            log.error("checkpoint failed (%s); the episode log keeps everything, retrying at the "
                      "next checkpoint", exc)
            Path(self.data_dir, "replay.npz.tmp").unlink(missing_ok=True)
            return
        self.log.drop_before(pos)
        log.info("checkpoint: %d episodes, %.1f MB in %.2f s", self.core.original.size,
                 size / 1e6, time.monotonic() - t0)

    def _restore(self) -> None:
        assert self.log is not None and self.data_dir is not None
        path = Path(self.data_dir) / "replay.npz"
        pos = LogPosition(0, 0)
        if path.exists():
            try:
                state = snapshot.load(path)
                self.core.load_state_dict(state["core"])
                self.limiter.load_state_dict(state["limiter"])
            except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile,
                    zlib.error) as exc:
                raise ValueError(f"cannot restore the replay from {path}: "
                                 f"{type(exc).__name__}: {exc} (damaged, or a checkpoint of "
                                 "another configuration? move the data directory away to "
                                 "start afresh)") from None
            self.last_seq = {(a, i): int(s) for a, i, s in state["last_seq"]}
            self.inserts_by_actor = Counter(state["inserts_by_actor"])
            self.warmup_inserted = int(state.get("warmup_inserted", 0))  # absent before warm-up
            if "inserted" not in state["core"]:  # a snapshot from before the core counted
                self.core.inserted = self.limiter.inserted
                self.core.refill_due = float(state.get("refill_due", 0.0))
            pos = LogPosition(int(state["log_segment"]), int(state["log_offset"]))
            self.restored["checkpoint_episodes"] = self.core.original.size
        segments = self.log.segments()
        if not path.exists() and segments and segments[0] > 0:
            log.error("%s is missing but the episode log starts at segment %d: the inserts of "
                      "the earlier segments, which only that checkpoint held, are lost; "
                      "restoring what the log has", path, segments[0])
        replayed = 0
        for payload in self.log.read_from(pos):
            if payload == SAMPLED_RECORD:
                self.limiter.sample()
                self.restored["log_samples"] += 1
                continue
            req = decode_insert(payload, self.spec, self.cfg.agent.heads,
                                self.cfg.cycle_episodes())
            self._apply_insert(req)
            replayed += req.episodes.n_episodes
        self.restored["log_episodes"] = replayed
        if path.exists() or replayed:
            log.info("restored %d episodes from the checkpoint and %d from the log (%d inserted "
                     "in all)", self.restored["checkpoint_episodes"], replayed,
                     self.limiter.inserted)

    def close(self) -> None:
        self._flush_acks()
        for _, query, _, _ in self.parked:
            bus.reply(query, encode("busy", {"waited_s": 0.0}))
        self.parked.clear()
        if self.log is not None:
            self.checkpoint()
            self.log.close()
        self.inbox.close()
        bus.undeclare_all([self.metrics_pub, self.token])
