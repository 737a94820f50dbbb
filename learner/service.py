"""The learner on the bus: asks the replay for one minibatch per head, updates all heads, publishes
weights every cycle (and answers late joiners with the latest), owns epochs, metrics and
checkpoints.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import torch
import zenoh

from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError, decode, encode
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    decode_control,
    decode_evaluations,
    decode_metrics,
    decode_norm,
    encode_control,
    encode_metrics,
    encode_weights,
)
from bher.common.config.flags import DEFAULT_PREFETCH
from bher.common.config.settings import TrainConfig
from bher.common.types import EnvSpec
from bher.learner.build import make_learner
from bher.learner.bus_replay import BusReplay
from bher.learner.checkpoint import load_checkpoint_file, save_checkpoint
from bher.learner.evaluations import EvaluationBook, reconcile_metrics
from bher.learner.metrics import MetricsLog, epoch_line
from bher.learner.publisher import WeightsPublisher

log = logging.getLogger("bher.learner")


class LearnerService:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, session: zenoh.Session, keys: Keys,
                 run_dir: Path, *, ident: str = "0", device: str = "cpu",
                 eval_wait_s: float = 300.0, request_timeout_s: float = 10.0,
                 tensorboard: bool = True, checkpoint_every: int = 1000,
                 eval_lag: int = 1, publish_every_s: float = 0.0,
                 prefetch: int = DEFAULT_PREFETCH) -> None:
        self.cfg, self.spec, self.session, self.keys = cfg, spec, session, keys
        self.run_dir, self.ident = run_dir, ident
        self.eval_wait_s, self.request_timeout_s = eval_wait_s, request_timeout_s
        self.eval_lag = eval_lag
        self.prefetch = prefetch  # minibatch requests in flight (learner/bus_replay.py)
        # asynchronous runs may bound the weights traffic: at most one publication this often
        self.publish_every_s = publish_every_s
        self._published_at = -float("inf")
        self.tensorboard = tensorboard
        self.loop = make_learner(cfg, spec, device)
        self.agent = self.loop.agent
        self.wall_offset = 0.0
        self.resumed = False
        self.checkpoint_every = checkpoint_every
        self.instance = uuid.uuid4().hex[:12]
        self.book = EvaluationBook(self.instance)  # epoch rows waiting for their evaluation
        self.stop_requested = threading.Event()
        self.pub_policy = bus.publisher(session, keys.policy_weights)
        self.pub_critic = bus.publisher(session, keys.critic_weights)
        # the weights go out from a thread of their own (learner/publisher.py); lock-step runs
        # send every version (set in `run`, once the replay has said which it is)
        self.publisher = WeightsPublisher([self.pub_policy, self.pub_critic])
        self.publish_s_max = 0.0  # the longest the update loop spent handing weights over
        self.pub_metrics = bus.publisher(session, keys.metrics("learner"))
        self.pub_control = bus.publisher(session, keys.control)
        small = bus.SMALL_MESSAGE_BYTES  # its queries carry nothing; metrics and control little
        self.inbox = bus.Inbox(session)
        self.inbox.queryable("policy", keys.policy_weights, small)
        self.inbox.queryable("critic", keys.critic_weights, small)
        self.inbox.subscriber("eval", keys.metrics("evaluator"), max_item_bytes=small)
        self.inbox.subscriber("control", keys.control, max_item_bytes=small)
        self.token = session.liveliness().declare_token(keys.alive("learner", ident))

    # -- the one loop's queries and messages: weights for late joiners, results, stop ---------

    def serve_inbox(self, timeout: float = 0.0) -> None:
        """Answer what arrived (waiting up to `timeout` for the first item): called by the
        training loop between updates, and while it waits for a minibatch or an evaluation,
        so that one thread does all of the learner's work (Sample Factory's event loop)."""
        item = self.inbox.get(timeout=timeout)
        while item is not None:
            self._handle(*item)
            item = self.inbox.get(timeout=0.0)

    def _handle(self, name: str, obj: Any) -> None:
        try:
            if name in ("policy", "critic"):
                if bus.refuse_oversized(obj):  # the payload is ignored, but bounded
                    return
                latest = self.publisher.latest  # the newest version encoded
                payload = latest[0 if name == "policy" else 1] if latest else None
                if payload is None:
                    bus.reply_error(obj, encode("error", {"code": "not_ready",
                                                          "error": "no weights yet"}))
                else:
                    bus.reply(obj, payload)
            elif name == "eval":  # subscribed on metrics/evaluator: the key is the sender
                _, event, values = decode_metrics(obj, "evaluator")
                epoch = int(values["epoch"]) if event == "eval" else 0  # checked by decode
                if 1 <= epoch <= self.cfg.epochs:  # bounded: only this run's epochs
                    self.book.record(epoch, float(values["success_rate"]))
            elif name == "control" and decode_control(obj) == "stop":
                self.stop_requested.set()
        except Exception as exc:  # no message may stop the learner
            log.warning("ignored a bad %s message: %s", name, exc)

    # -- weights ------------------------------------------------------------------------------

    def publish_weights(self, epoch: int = 0) -> None:
        """Publish policy and critic; `epoch` (1-based) when this publication closes one. The
        messages are encoded here (a copy of the weights as they are now) and put on the bus
        by the publisher's thread."""
        t0 = time.perf_counter()
        self._encode_and_offer(epoch)
        self.publish_s_max = max(self.publish_s_max, time.perf_counter() - t0)

    def _encode_and_offer(self, epoch: int) -> None:
        a, version, instance = self.agent, self.version, self.instance

        def copy(d: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
            return {k: v.clone() for k, v in d.items()}  # the next update changes them

        actor, critic, norm = copy(a.actor_state()), copy(a.critic_state()), copy(a.norm_state())

        def encode() -> list[bytes]:  # on the publisher's thread
            # the critic's reader (the replay) holds the statistics: they never go back to it
            return [encode_weights("policy", version, epoch, actor, norm, instance),
                    encode_weights("critic", version, epoch, critic, {}, instance)]

        self.publisher.offer(encode)
        self._published_at = time.monotonic()

    # -- training -----------------------------------------------------------------------------

    @property
    def version(self) -> int:
        """Completed cycles; the weights published after cycle c carry c."""
        return self.loop.version

    @property
    def epoch(self) -> int:
        """Completed epochs."""
        return self.loop.epoch

    def run(self, stop: threading.Event) -> list[float]:
        """Train up to cfg.epochs epochs (continuing a resumed run); returns the success rate
        of each epoch written. Leaves a checkpoint however it ends."""
        cfg = self.cfg
        total = cfg.epochs * cfg.n_cycles
        stop_any = bus.AnyEvent(stop, self.stop_requested)
        metrics = MetricsLog(self.run_dir, self.tensorboard, append=self.resumed)
        written: list[float] = []
        start = time.perf_counter() - self.wall_offset
        replay = BusReplay(self.session, self.keys, self.spec, self.ident,
                           self.request_timeout_s, stop_any, lambda: self.version,
                           self.prefetch, idle=self.serve_inbox)
        lockstep = self._replay_is_lockstep(stop_any)
        self.publisher.every = lockstep  # lock-step: every version goes out, in order
        if self.publish_every_s > 0 and lockstep:
            log.warning("--publish-every %g ignored: the replay runs lock-step, where the "
                        "actors and the replay wait for every version", self.publish_every_s)
            self.publish_every_s = 0.0
        if self.version == 0:
            self._await_warmup(stop_any)
        self.publish_weights()
        if self.resumed:  # evaluations published while this learner was down
            self._fetch_evaluations()
        log.info("learner publishing weights on %s; training %d epochs x %d cycles x %d "
                 "updates%s", self.keys.policy_weights, cfg.epochs, cfg.n_cycles, cfg.n_batches,
                 f" from epoch {self.epoch}, version {self.version}" if self.resumed else "")
        last_ckpt = [self.agent.updates]

        def checkpoint() -> None:
            self.save_checkpoint(start)
            last_ckpt[0] = self.agent.updates

        def on_cycle(closes: bool) -> None:
            if closes or time.monotonic() - self._published_at >= self.publish_every_s:
                self.publish_weights(self.epoch if closes else 0)
            self.pub_metrics.put(encode_metrics("learner", "cycle", {
                "epoch": self.epoch + (0 if closes else 1),
                "cycle": (self.version - 1) % cfg.n_cycles + 1, "version": self.version,
                "updates": self.agent.updates}))
            if not closes:
                self._flush(metrics, written)  # rows whose evaluation is in
                if self.agent.updates - last_ckpt[0] >= self.checkpoint_every:
                    checkpoint()

        def on_epoch(row: dict[str, float]) -> None:
            self.book.close_epoch(self.epoch, row)
            self.pub_metrics.put(encode_metrics("learner", "epoch", {
                k: v for k, v in row.items() if k != "success_rate"}))
            if self.version < total:
                self._pace_to_evaluation(metrics, written, stop_any)
            self._flush(metrics, written)
            checkpoint()

        finished = False
        try:
            self.loop.run(replay, on_cycle=on_cycle, on_epoch=on_epoch, stop=stop_any.is_set,
                          wall_s=lambda: time.perf_counter() - start)
            finished = self.version >= total
            if finished:
                self._await_evaluations(metrics, written, stop)
        except InterruptedError:
            pass
        finally:
            self._flush(metrics, written)
            self.save_checkpoint(start)  # holds the rows still waiting for an evaluation
            if finished:
                self._flush(metrics, written, final=True)
            else:
                log.info("learner stopped at epoch %d, version %d (checkpoint saved)",
                         self.epoch, self.version)
            metrics.close()
        return written

    def _await_warmup(self, stop: bus.AnyEvent, timeout_s: float = 600.0) -> None:
        """Before the first weights of a lock-step run: wait for the replay to hold the run's
        warm-up (random_init) episodes and take its input statistics, so that the first policy
        episodes act under them, as in Algorithm 2 (and `bher train`), not under the untrained
        normalizer. An asynchronous run takes them if they are complete, and does not wait
        (actors of some heads may come later)."""
        quota = self.cfg.warmup_rounds() * self.cfg.cycle_episodes()
        if quota == 0:
            return
        deadline, said = time.monotonic() + timeout_s, False
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                msg = decode(bus.request(self.session, self.keys.stats, encode(
                    "stats", {"norm": True}), timeout=2.0), "stats")
                stored = int(msg.get("warmup_stored", -1))
                if stored < 0:  # a replay that does not say: go on without
                    log.warning("the replay does not report its warm-up; the first weights "
                                "act under the initial normalizer")
                    return
                if stored >= quota:
                    norm = decode_norm(msg["norm"], self.spec)
                    self.agent.set_normalizer(norm["o"], norm["g"])
                    log.info("the replay holds the %d warm-up episodes; first weights under "
                             "their statistics", stored)
                    return
                if not msg.get("lockstep"):  # asynchronous: actors need not wait for all heads
                    return
            except (bus.NoReply, bus.RemoteError, ProtocolError, KeyError) as exc:
                log.debug("no warm-up statistics from the replay yet: %s", exc)
            if not said:
                log.info("waiting for the actors' warm-up episodes (%d) in the replay", quota)
                said = True
            self.serve_inbox(0.1)
        if not stop.is_set():
            log.warning("no complete warm-up in the replay after %.0f s; the first weights act "
                        "under the initial normalizer", timeout_s)

    def _replay_is_lockstep(self, stop: bus.AnyEvent) -> bool:
        """The replay's own word (stats `lockstep`), waited for as the samples would be."""
        try:
            msg, _ = bus.request_until_served(self.session, self.keys.stats, encode("stats", {}),
                                              self.request_timeout_s, stop, "replay", log)
        except InterruptedError:
            return False
        return bool(msg.get("lockstep"))

    def _fetch_evaluations(self) -> list[int] | None:
        """Ask the evaluator for every result it has and take those this run needs
        (`EvaluationBook.take`): evaluations published while this learner was down are
        otherwise lost. Returns the evaluator's pending epochs, or None when no evaluator
        answered."""
        try:
            payload = bus.request(self.session, self.keys.evaluations, None, timeout=2.0)
            results, pending = decode_evaluations(payload, self.cfg.epochs)
        except (bus.NoReply, bus.RemoteError, ProtocolError) as exc:
            log.debug("no evaluations from the evaluator: %s", exc)
            return None
        self.book.take(results)
        return pending

    def _await_evaluations(self, metrics: MetricsLog, written: list[float],
                           stop: threading.Event) -> None:
        """At the end: write the rows as their evaluations come, for as long as one can still
        come (an evaluator is up and holds those epochs' weights), at most eval_wait_s."""
        deadline = time.monotonic() + self.eval_wait_s
        while self.book.pending and not stop.is_set() and time.monotonic() < deadline:
            self._flush(metrics, written)
            if not self.book.pending:
                return
            pending = self._fetch_evaluations()
            self._flush(metrics, written)
            missing = self.book.missing()
            if not missing:
                continue
            if pending is None and not self._evaluator_alive():
                log.warning("no evaluator: epochs %s stay without a success rate",
                            sorted(missing))
                return
            if pending is not None and not missing & set(pending):
                # their weights may still be on the way (published, not yet taken in by an
                # evaluator busy with the epoch before): once evaluated or held, wait on
                self.serve_inbox(1.0)
                again = self._fetch_evaluations()
                if again is not None and (missing & set(again) or missing - self.book.missing()):
                    continue
                log.warning("the evaluator holds no weights of epochs %s: they stay without "
                            "a success rate", sorted(self.book.missing()))
                return
            self.serve_inbox(0.2)

    def _pace_to_evaluation(self, metrics: MetricsLog, written: list[float],
                            stop: bus.AnyEvent | threading.Event) -> None:
        """Before the next epoch: wait until every epoch but the last `eval_lag` has its
        evaluation, while an evaluator is alive (at most eval_wait_s). On shared cores a
        learner and actors that race ahead take the CPU the evaluator needs: the success
        rates, and the run's end, then trail training by many epochs."""
        if self.eval_lag < 0:
            return
        deadline = time.monotonic() + self.eval_wait_s
        next_alive_check, said = 0.0, False
        while not stop.is_set() and time.monotonic() < deadline:
            late = self.book.late(self.epoch, self.eval_lag)
            if not late:
                return
            if time.monotonic() >= next_alive_check:
                if not self._evaluator_alive():
                    return  # no evaluator: nothing to wait for
                # a result whose publication this learner missed (its session stalled, the
                # network dropped it) is still held by the evaluator: ask for what it has
                self._fetch_evaluations()
                if not self.book.late(self.epoch, self.eval_lag):
                    return
                next_alive_check = time.monotonic() + 5.0
            if not said:
                log.info("epoch %d done; waiting for the evaluation of epochs %s", self.epoch,
                         late)
                said = True
            self._flush(metrics, written)
            self.serve_inbox(0.05)

    def _evaluator_alive(self) -> bool:
        try:
            replies = list(self.session.liveliness().get(self.keys.all_alive("evaluator"),
                                                         timeout=1.0))
        except Exception:
            return False
        return any(r.ok is not None for r in replies)

    def _flush(self, metrics: MetricsLog, written: list[float], final: bool = False) -> None:
        """Write the epoch rows, in order, whose evaluations are in (with `final`, all of them,
        NaN where none came); waiting for more is `_await_evaluations`'s job."""
        for row in self.book.ready_rows(final):
            metrics.write(row)
            written.append(row["success_rate"])
            log.info("%s", epoch_line(row))

    def save_checkpoint(self, start: float | None = None) -> Path:
        """The learner's checkpoint (learner/checkpoint.py) with the rows still waiting for an
        evaluation and the evaluations already in."""
        wall = time.perf_counter() - start if start is not None else self.wall_offset
        pending, evals = self.book.state()
        return save_checkpoint(self.run_dir / "checkpoint.pt", self.loop, self.cfg, self.spec,
                               wall_s=wall, pending=pending, evals=evals)

    def load_checkpoint(self, path: Path) -> None:
        state = load_checkpoint_file(path, self.agent.device)
        if state.get("spec") != self.spec._asdict():
            raise ValueError(f"checkpoint {path} is for env dims {state['spec']}, "
                             f"not {self.spec._asdict()}")
        self.loop.load_state_dict(state)
        self.wall_offset = float(state["wall_s"])
        torch.set_rng_state(state["torch_rng"])
        # rows metrics.csv already has (written after the checkpoint) are not written again
        self.book.load(reconcile_metrics(self.run_dir / "metrics.csv", self.epoch,
                                         dict(state["pending"])), state["evals"])
        self.resumed = True
        log.info("resumed from %s: epoch %d, version %d, %d updates", path, self.epoch,
                 self.version, self.agent.updates)

    def announce_stop(self) -> None:
        self.publisher.flush()  # the last weights before the word to stop
        self.pub_control.put(encode_control("stop"))

    def close(self) -> None:
        self.publisher.close()
        log.info("weights: %d versions sent, %d superseded before they went out; the update "
                 "loop's longest hand-over %.1f ms, the longest put %.1f ms",
                 self.publisher.sent, self.publisher.dropped, 1e3 * self.publish_s_max,
                 1e3 * self.publisher.put_s_max)
        self.inbox.close()
        bus.undeclare_all([self.pub_policy, self.pub_critic, self.pub_metrics,
                           self.pub_control, self.token])
