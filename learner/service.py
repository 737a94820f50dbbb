"""The learner on the bus: asks the replay for one minibatch per head, updates all heads, publishes
weights every cycle (and answers late joiners with the latest), owns epochs and checkpoints,
and writes its part of each epoch's row (learner.csv, joined into metrics.csv with the
evaluator's results: bher.common.metrics) without waiting for the evaluation.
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
    decode_norm,
    encode_control,
    encode_metrics,
    policy_parts,
)
from bher.common.config.flags import DEFAULT_PREFETCH
from bher.common.config.settings import TrainConfig
from bher.common.metrics import (
    LEARNER_COLUMNS,
    LEARNER_CSV,
    PartLog,
    epoch_line,
    join_metrics,
    keep_rows_through,
)
from bher.common.process import shorten_switch_interval
from bher.common.types import EnvSpec
from bher.learner.build import make_learner
from bher.learner.bus_replay import BusReplay
from bher.learner.checkpoint import load_checkpoint_file, save_checkpoint
from bher.learner.publish_process import PublisherProcess
from bher.learner.publisher import (
    ThreadPublisher,
    answer_weights_query,
    weights_publishers,
    weights_queryables,
)

log = logging.getLogger("bher.learner")


class LearnerService:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, session: zenoh.Session, keys: Keys,
                 run_dir: Path, *, ident: str = "0", device: str = "cpu",
                 request_timeout_s: float = 10.0, tensorboard: bool = True,
                 checkpoint_every: int = 1000, publish_every_s: float = 0.0,
                 prefetch: int = DEFAULT_PREFETCH,
                 publish_bus: bus.BusOptions | None = None,
                 publish_cpus: set[int] | None = None) -> None:
        """`publish_bus`: the weights' encoding and puts in a process of their own, with a
        session opened from these options (the learner's own: its user, its access rules);
        None: from a thread of this process (learner/publisher.py). `publish_cpus`: that
        process's cores (None: the learner's own)."""
        self.cfg, self.spec, self.session, self.keys = cfg, spec, session, keys
        self.run_dir, self.ident = run_dir, ident
        self.request_timeout_s = request_timeout_s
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
        self.stop_requested = threading.Event()
        # the policy also as its parts (the trunk, each head), for actors that fetch only the
        # heads they play; the whole message for the evaluator
        self.parts = list(policy_parts(self.agent.actor_state(), cfg.agent.heads))
        # lock-step runs send every version (set in `run`, once the replay has said which it
        # is); the weights keys (puts and the late joiners' queries) belong to the publisher
        self.weights_pubs: list[zenoh.Publisher] = []
        self.publisher: ThreadPublisher | PublisherProcess
        if publish_bus is not None:
            self.publisher = PublisherProcess(publish_bus, keys.run, self.parts,
                                              cfg.agent.heads, self._states(),
                                              cpus=publish_cpus)
        else:
            # While its thread encodes, the update loop takes the GIL back after each kernel
            # within 0.5 ms, not 5
            shorten_switch_interval()
            self.weights_pubs = weights_publishers(session, keys, self.parts)
            self.publisher = ThreadPublisher(self.weights_pubs, cfg.agent.heads)
        self.publish_s_max = 0.0  # the longest the update loop spent handing weights over
        self.pub_metrics = bus.publisher(session, keys.metrics("learner"))
        self.pub_control = bus.publisher(session, keys.control)
        small = bus.SMALL_MESSAGE_BYTES  # control is little
        self.inbox = bus.Inbox(session)
        if isinstance(self.publisher, ThreadPublisher):
            weights_queryables(self.inbox, keys)
        self.inbox.subscriber("control", keys.control, max_item_bytes=small)
        self.token = session.liveliness().declare_token(keys.alive("learner", ident))

    # -- the one loop's queries and messages: weights for late joiners, stop -----------------

    def serve_inbox(self, timeout: float = 0.0) -> None:
        """Answer what arrived (waiting up to `timeout` for the first item): called by the
        training loop between updates, and while it waits for a minibatch, so that one
        thread does all of the learner's work (Sample Factory's event loop)."""
        item = self.inbox.get(timeout=timeout)
        while item is not None:
            self._handle(*item)
            item = self.inbox.get(timeout=0.0)

    def _handle(self, name: str, obj: Any) -> None:
        if name in ("policy", "critic", "part") and isinstance(self.publisher, ThreadPublisher):
            answer_weights_query(name, obj, self.publisher.latest, self.parts)
            return
        try:
            if name == "control" and decode_control(obj) == "stop":
                self.stop_requested.set()
        except Exception as exc:  # no message may stop the learner
            log.warning("ignored a bad %s message: %s", name, exc)

    # -- weights ------------------------------------------------------------------------------

    def publish_weights(self, epoch: int = 0) -> None:
        """Publish policy and critic; `epoch` (1-based) when this publication closes one. A
        copy of the weights as they are now goes to the publisher (a thread, or a process of
        its own), which encodes them and puts the messages on the bus."""
        t0 = time.perf_counter()
        self._encode_and_offer(epoch)
        self.publish_s_max = max(self.publish_s_max, time.perf_counter() - t0)

    def _states(self) -> list[dict[str, torch.Tensor]]:
        a = self.agent
        return [a.actor_state(), a.critic_state(), a.norm_state()]

    def _encode_and_offer(self, epoch: int) -> None:
        # a copy of the weights as they are now goes to the publisher, which encodes it
        self.publisher.offer_states(self._states(), self.version, epoch, self.instance)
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

    def run(self, stop: threading.Event) -> None:
        """Train up to cfg.epochs epochs (continuing a resumed run), writing each epoch's part
        of its row as the epoch closes; the evaluator writes the success rates. Leaves a
        checkpoint however it ends."""
        cfg = self.cfg
        stop_any = bus.AnyEvent(stop, self.stop_requested)
        rows = PartLog(self.run_dir, LEARNER_CSV, LEARNER_COLUMNS, self.tensorboard,
                       append=self.resumed)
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
            if not closes and self.agent.updates - last_ckpt[0] >= self.checkpoint_every:
                checkpoint()

        def on_epoch(row: dict[str, float]) -> None:
            # the row before the checkpoint: a crash between the two leaves a row that the
            # resumed learner drops (keep_rows_through) and writes again
            part = {k: v for k, v in row.items() if k != "success_rate"}  # the evaluator's
            rows.write({**part, "instance": self.instance})
            self.pub_metrics.put(encode_metrics("learner", "epoch", part))
            log.info("%s", epoch_line(part))
            checkpoint()

        try:
            self.loop.run(replay, on_cycle=on_cycle, on_epoch=on_epoch, stop=stop_any.is_set,
                          wall_s=lambda: time.perf_counter() - start)
        except InterruptedError:
            pass
        finally:
            self.save_checkpoint(start)
            if self.version < cfg.epochs * cfg.n_cycles:
                log.info("learner stopped at epoch %d, version %d (checkpoint saved)",
                         self.epoch, self.version)
            rows.close()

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

    def save_checkpoint(self, start: float | None = None) -> Path:
        """The learner's checkpoint (learner/checkpoint.py)."""
        wall = time.perf_counter() - start if start is not None else self.wall_offset
        return save_checkpoint(self.run_dir / "checkpoint.pt", self.loop, self.cfg, self.spec,
                               wall_s=wall)

    def load_checkpoint(self, path: Path) -> None:
        state = load_checkpoint_file(path, self.agent.device)
        if state.get("spec") != self.spec._asdict():
            raise ValueError(f"checkpoint {path} is for env dims {state['spec']}, "
                             f"not {self.spec._asdict()}")
        self.loop.load_state_dict(state)
        self.wall_offset = float(state["wall_s"])
        torch.set_rng_state(state["torch_rng"])
        # rows written after the checkpoint belong to epochs that will be trained again
        keep_rows_through(self.run_dir / LEARNER_CSV, self.epoch)
        join_metrics(self.run_dir)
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
        bus.undeclare_all([*self.weights_pubs, self.pub_metrics, self.pub_control, self.token])
