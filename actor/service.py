"""Actors on the bus: play episodes for their heads with the latest weights and insert them;
the evaluator plays every head without noise on the weights that close each epoch.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from bher.actor.build import make_evaluator, make_explorer
from bher.common.bus import session as bus
from bher.common.bus.codec import ProtocolError
from bher.common.bus.keys import Keys
from bher.common.bus.messages import (
    TRUNK,
    Weights,
    decode_control,
    encode_insert,
    encode_metrics,
    weights_bytes_bound,
)
from bher.common.bus.weights import PolicyPartsFollower, WeightsFollower
from bher.common.config.settings import TrainConfig
from bher.common.metrics import EVALUATION_COLUMNS, EVALUATIONS_CSV, PartLog, epoch_line
from bher.common.nets.policy import Policy
from bher.common.types import EnvSpec, Episodes

log = logging.getLogger("bher.actor")


class _StopWord:
    """The run's stop, published on the bus: `is_set` first takes in what arrived (`poll`), so
    that a stop is seen at once also by a wait that polls nothing else (an insert's retries,
    `bus.AnyEvent`), in the process's one thread."""

    def __init__(self, client: _WeightsClient) -> None:
        self.client, self._set = client, threading.Event()

    def set(self) -> None:
        self._set.set()

    def is_set(self) -> bool:
        if not self._set.is_set():
            self.client.poll()
        return self._set.is_set()


class _WeightsClient:
    """The process's policy weights and the run's stop signal. With `heads`, only the trunk
    and those heads' parts are fetched (`PolicyPartsFollower`); without, the whole network
    (`WeightsFollower`: the evaluator, which plays every head)."""

    def __init__(self, session: zenoh.Session, keys: Keys, policy: Policy, role: str,
                 ident: str, keep_epoch_weights: bool = False,
                 heads: list[int] | None = None) -> None:
        self.policy = policy

        def load(w: Weights) -> None:
            policy.load_weights(w.params, w.norm, w.version)

        params, norm = policy.actor.state_dict(), policy.norm.state_dict()
        self.inbox = bus.Inbox(session)
        self.follower: WeightsFollower | PolicyPartsFollower
        if heads is None:
            self.follower = WeightsFollower(session, keys.policy_weights, "policy", params, norm,
                                            load, keep_epochs=keep_epoch_weights)
            self.key = keys.policy_weights
            self.inbox.subscriber("weights", keys.policy_weights,
                                  max_item_bytes=weights_bytes_bound(params, norm))
        else:
            parts = PolicyPartsFollower(session, keys, heads, params, norm,
                                        policy.actor.state_dict, load)
            for part, key in parts.keys_of_parts().items():
                self.inbox.subscriber(f"part:{part}", key, max_item_bytes=weights_bytes_bound(
                    parts.likes[part], norm if part == TRUNK else {}))
            self.follower, self.key = parts, keys.policy_part("*")
        self.inbox.subscriber("control", keys.control, max_item_bytes=bus.SMALL_MESSAGE_BYTES)
        self.token = session.liveliness().declare_token(keys.alive(role, ident))
        self.stop_requested = _StopWord(self)
        self.errors = 0

    @property
    def epoch_weights(self) -> deque[Weights]:
        if not isinstance(self.follower, WeightsFollower):
            raise TypeError("only a whole-network follower keeps epoch weights")
        return self.follower.epoch_weights

    @property
    def received(self) -> int:
        return self.follower.received

    def poll(self, timeout: float = 0.0) -> None:
        """Take whatever arrived (waiting up to `timeout` for the first item)."""
        item = self.inbox.get(timeout)
        while item is not None:
            name, payload = item
            try:
                if name == "weights" and isinstance(self.follower, WeightsFollower):
                    self.follower.offer(payload)
                elif name.startswith("part:") and isinstance(self.follower,
                                                             PolicyPartsFollower):
                    self.follower.offer(name.split(":", 1)[1], payload)
                elif decode_control(payload) == "stop":
                    self.stop_requested.set()
            except ProtocolError as exc:
                self.errors += 1
                log.warning("ignored a bad %s message: %s", name, exc)
            item = self.inbox.get(0.0)

    def join(self, stop: threading.Event) -> None:
        """Wait for the first weights: ask the learner's queryable, or wait for a publication."""
        warned = False
        while self.follower.version < 0 and not (stop.is_set() or self.stop_requested.is_set()):
            if not self.follower.fetch(2.0) and not warned:
                log.warning("waiting for the learner's weights on %s", self.key)
                warned = True
            self.poll(timeout=0.5)
        if self.follower.version >= 0:
            log.info("weights version %d received", self.follower.version)

    def wait_newer(self, received: int, stop: Any) -> None:
        """Until weights newer than the `received`-th arrive (Algorithm 2's lock-step)."""
        while self.received <= received and not (stop.is_set() or self.stop_requested.is_set()):
            self.poll(timeout=0.2)

    def close(self) -> None:
        self.inbox.close()
        bus.undeclare_all([self.token])


class ActorService:
    """Hosts `heads`: one env per head, stepped in lock-step with one batched policy call."""

    def __init__(self, cfg: TrainConfig, spec: EnvSpec, session: zenoh.Session, keys: Keys,
                 heads: list[int], *, ident: str, sync: bool,
                 request_timeout_s: float = 10.0, whole_weights: bool = False) -> None:
        bad = [h for h in heads if not 0 <= h < cfg.agent.heads]
        if bad or not heads:
            raise ValueError(f"heads {bad or heads} not in [0, {cfg.agent.heads})")
        self.cfg, self.keys, self.session, self.heads = cfg, keys, session, heads
        self.ident, self.sync, self.request_timeout_s = ident, sync, request_timeout_s
        # the head of each env (HER-style: one head, 8 envs), each row its head's streams
        self.rollouts = make_explorer(cfg, spec, heads)
        self.rows = self.rollouts.heads.tolist()
        self.policy = self.rollouts.policy
        try:
            # the trunk and its own heads' layers only, unless asked for the whole network
            self.weights = _WeightsClient(session, keys, self.policy, "actor", ident,
                                          heads=None if whole_weights else heads)
        except BaseException:
            self.rollouts.close()
            raise
        self.pub_metrics = bus.publisher(session, keys.metrics(f"actor-{ident}"))
        # (seq, episodes, weights version, warm-up?), each resent until acknowledged
        self.unacked: deque[tuple[int, Episodes, int, bool]] = deque()
        self.instance = uuid.uuid4().hex[:12]  # a restart is a new instance: seq from 0
        self.seq = 0
        self.inserted = 0
        self.refused = 0
        self.warmup_done = False

    def _insert(self, stop: threading.Event) -> float:
        waited = 0.0
        while self.unacked:
            seq, episodes, version, warmup = self.unacked[0]
            payload = encode_insert(self.ident, self.instance, seq, self.rows, episodes,
                                    version, warmup)
            try:
                msg, w = bus.request_until_served(self.session, self.keys.insert(self.ident),
                                                  payload,
                                                  self.request_timeout_s, stop, "replay", log)
            except bus.RemoteError as exc:  # refused for good: resending cannot help
                log.error("the replay refused episodes %d: %s (dropped)", seq, exc)
                self.unacked.popleft()
                self.refused += episodes.n_episodes
                continue
            waited += w  # includes the replay's parking of the final attempt
            self.unacked.popleft()
            if warmup and msg.get("stored") == 0 and not msg.get("duplicate"):
                log.info("the replay holds the run's warm-up episodes already; skipping ours")
                self.warmup_done = True
            else:
                self.inserted += episodes.n_episodes
        return waited

    def _warmup(self, stop: threading.Event) -> None:
        """The authors' random_init, this actor's share: rounds of uniformly random-action
        episodes of its rows, inserted as warm-up before any policy episode (they need no
        weights, so they overlap the learner's start)."""
        rounds = self.cfg.warmup_rounds()
        for episodes in self.rollouts.warmup(rounds):
            if self.warmup_done or stop.is_set():
                return
            self.unacked.append((self.seq, episodes, -1, True))
            self.seq += 1
            self._insert(stop)
        if rounds:
            log.info("actor %s: %d warm-up episodes of random actions inserted", self.ident,
                     self.inserted)

    def run(self, stop: threading.Event) -> None:
        stop_any = bus.AnyEvent(stop, self.weights.stop_requested)
        try:
            self._warmup(stop_any)
        except InterruptedError:
            return
        self.weights.join(stop_any)
        log.info("actor %s playing heads %s (%s)", self.ident, self.heads,
                 "lock-step" if self.sync else "asynchronous")
        try:
            while not stop_any.is_set():
                self.weights.poll()
                version, received = self.policy.version, self.weights.received
                t0 = time.perf_counter()
                episodes = self.rollouts.generate(explore=True)
                play_s = time.perf_counter() - t0
                self.unacked.append((self.seq, episodes, version, False))
                self.seq += 1
                waited = self._insert(stop_any)
                self.pub_metrics.put(encode_metrics(f"actor-{self.ident}", "episodes", {
                    "episodes": self.inserted, "env_steps": self.rollouts.steps,
                    "steps_per_s": episodes.n_episodes * episodes.horizon / play_s,
                    "train_success": float(episodes.success.mean()), "version": version,
                    "insert_wait_s": waited, "refused": self.refused,
                    "bad_messages": self.weights.errors}))
                if self.sync:  # Algorithm 2: the next cycle's episodes use the next weights
                    self.weights.wait_newer(received, stop_any)
        except InterruptedError:
            pass
        log.info("actor %s stops after %d episodes (%d unacknowledged), weights version %d",
                 self.ident, self.inserted, sum(e.n_episodes for _, e, _, _ in self.unacked),
                 self.policy.version)

    def close(self) -> None:
        self.rollouts.close()
        self.weights.close()
        bus.undeclare_all([self.pub_metrics])


class EvaluatorService:
    """After each epoch: every head, no noise, n_test_rollouts episodes; success at the end.
    Each result is written where it is made, evaluations.csv in the run directory, and joined
    into metrics.csv (bher.common.metrics); it is also published for `bher run`'s progress
    line. The learner neither waits for the results nor paces the evaluator: once training is
    over (the learner's stop word) the evaluator plays the epochs it still holds, then exits."""

    def __init__(self, cfg: TrainConfig, spec: EnvSpec, session: zenoh.Session, keys: Keys,
                 run_dir: Path, *, ident: str = "0", tensorboard: bool = True) -> None:
        self.cfg = cfg
        # env_workers spreads the evaluation's simulators over this process and workers: its
        # 80 episodes an epoch (goal-reaching presets) are more env steps than training's
        self.rollouts = make_evaluator(cfg, spec, cfg.env_workers_for(cfg.cycle_episodes()))
        self.policy = self.rollouts.policy
        try:
            self.weights = _WeightsClient(session, keys, self.policy, "evaluator", ident,
                                          keep_epoch_weights=True)
            self.pub = bus.publisher(session, keys.metrics("evaluator"))
            # a restarted evaluator adds to the results of the one before
            self.results = PartLog(run_dir, EVALUATIONS_CSV, EVALUATION_COLUMNS, tensorboard,
                                   append=True)
        except BaseException:
            self.rollouts.close()  # stops any env workers
            raise
        self.evaluated = 0
        self.last_done = False  # the run's last epoch evaluated: nothing more will come

    def run(self, stop: threading.Event) -> None:
        log.info("evaluator waiting for the end of each epoch")

        def interrupt() -> None:  # between episodes: a signal stops the evaluation at once
            if stop.is_set():
                raise InterruptedError

        try:
            while not stop.is_set():
                self.weights.poll(timeout=0.1)
                if self.weights.epoch_weights:
                    self._evaluate(self.weights.epoch_weights.popleft(), interrupt)
                elif self.weights.stop_requested.is_set() or self.last_done:
                    # training is over (the learner's word, or the run's last epoch played:
                    # an evaluator that missed the word leaves too): the last epoch's weights
                    # went out before the word; take any still on the way, then leave once
                    # every one is played
                    self.weights.poll(timeout=0.5)
                    if not self.weights.epoch_weights:
                        log.info("training is over: %d epochs evaluated", self.evaluated)
                        return
        except InterruptedError:
            log.info("evaluator stopped; %d epochs evaluated", self.evaluated)

    def _evaluate(self, w: Weights, between: Callable[[], None]) -> None:
        self.policy.load_weights(w.params, w.norm, w.version)
        t0 = time.perf_counter()
        success = self.rollouts.evaluate(self.cfg.n_test_rollouts, between=between)
        row = {"epoch": w.epoch, "success_rate": success, "version": w.version,
               "instance": w.instance, "eval_s": time.perf_counter() - t0}
        self.results.write(row)
        self.evaluated += 1
        self.last_done = self.last_done or w.epoch >= self.cfg.epochs
        self.pub.put(encode_metrics("evaluator", "eval", {
            k: v for k, v in row.items() if k != "instance"}))
        log.info("%s", epoch_line({"epoch": w.epoch, "success_rate": success},
                                  f"(weights {w.version})"))

    def close(self) -> None:
        self.results.close()
        self.rollouts.close()
        self.weights.close()
        bus.undeclare_all([self.pub])


def parse_heads(text: str, n_heads: int) -> list[int]:
    """'3' -> [3]; '0-3' -> [0, 1, 2, 3]; '0,2,5-6' -> [0, 2, 5, 6]."""
    out: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            out.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise ValueError(f"heads {text!r}: expected N, N-M or a comma list of them") from None
    if not out or len(set(out)) != len(out) or not all(0 <= h < n_heads for h in out):
        raise ValueError(f"heads {text!r} must be distinct heads in [0, {n_heads})")
    return sorted(out)

