"""The learner on the bus: asks the replay for one minibatch per head, updates all heads, publishes
weights every cycle (and answers late joiners with the latest), owns epochs, metrics and
checkpoints.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from bher.common import bus
from bher.common.codec import ProtocolError, encode
from bher.common.config import TrainConfig, to_dict
from bher.common.keys import Keys
from bher.common.messages import (
    decode_batch,
    decode_control,
    decode_metrics,
    encode_control,
    encode_metrics,
    encode_sample_request,
    encode_weights,
)
from bher.common.types import EnvSpec
from bher.learner.ddpg import MultiHeadDDPG
from bher.learner.metrics import MetricsLog

log = logging.getLogger("bher.learner")


class LearnerServer:
    def __init__(self, cfg: TrainConfig, spec: EnvSpec, session: zenoh.Session, keys: Keys,
                 run_dir: Path, *, ident: str = "0", device: str = "cpu",
                 eval_wait_s: float = 300.0, request_timeout_s: float = 10.0,
                 tensorboard: bool = True) -> None:
        self.cfg, self.spec, self.session, self.keys = cfg, spec, session, keys
        self.run_dir, self.ident = run_dir, ident
        self.eval_wait_s, self.request_timeout_s = eval_wait_s, request_timeout_s
        self.tensorboard = tensorboard
        torch.manual_seed(cfg.seed)
        self.agent = MultiHeadDDPG(spec, cfg.agent, cfg.gamma(spec.horizon), device)
        self.version = 0  # completed cycles; the weights published after cycle c carry c
        self.epoch = 0  # completed epochs
        self._env_steps = 0  # as the replay counted them at the end of the last epoch
        self._latest: dict[str, bytes] = {}
        self._evals: dict[int, float] = {}
        self._lock = threading.Lock()
        self.stop_requested = threading.Event()
        self.pub_policy = bus.publisher(session, keys.policy_weights)
        self.pub_critic = bus.publisher(session, keys.critic_weights)
        self.pub_metrics = bus.publisher(session, keys.metrics("learner"))
        self.pub_control = bus.publisher(session, keys.control)
        self.inbox = bus.Inbox(session)
        self.inbox.queryable("policy", keys.policy_weights)
        self.inbox.queryable("critic", keys.critic_weights)
        self.inbox.subscriber("eval", keys.metrics("evaluator"))
        self.inbox.subscriber("control", keys.control)
        self.token = session.liveliness().declare_token(keys.alive("learner", ident))
        self._server = threading.Thread(target=self._serve_inbox, name="learner-inbox",
                                        daemon=True)
        self._server_stop = threading.Event()
        self._server.start()

    # -- the side thread: latest weights for late joiners, eval results, stop ----------------

    def _serve_inbox(self) -> None:
        while not self._server_stop.is_set():
            item = self.inbox.get(timeout=0.1)
            if item is None:
                continue
            name, obj = item
            try:
                if name in ("policy", "critic"):
                    payload = self._latest.get(name)
                    if payload is None:
                        bus.reply_error(obj, encode("error", {"code": "not_ready",
                                                              "error": "no weights yet"}))
                    else:
                        bus.reply(obj, payload)
                elif name == "eval":
                    who, event, values = decode_metrics(obj)
                    if event == "eval":
                        with self._lock:
                            self._evals[int(values["epoch"])] = float(values["success_rate"])
                elif name == "control" and decode_control(obj) == "stop":
                    self.stop_requested.set()
            except (ProtocolError, KeyError, ValueError) as exc:
                log.warning("ignored a bad %s message: %s", name, exc)

    # -- weights ------------------------------------------------------------------------------

    def publish_weights(self, epoch: int = 0) -> None:
        """Publish policy and critic; `epoch` (1-based) when this publication closes one."""
        a = self.agent
        norm = a.norm_state()
        policy = encode_weights("policy", self.version, epoch, a.actor_state(), norm)
        critic = encode_weights("critic", self.version, epoch, a.critic_state(), norm)
        self._latest = {"policy": policy, "critic": critic}
        self.pub_policy.put(policy)
        self.pub_critic.put(critic)

    # -- training -----------------------------------------------------------------------------

    def _sample(self, stop: threading.Event) -> tuple[Any, dict[str, Any]]:
        req = encode_sample_request(self.ident, self.cfg.agent.heads, self.cfg.batch_size)
        try:
            msg, _ = bus.request_until_served(self.session, self.keys.sample, req,
                                              self.request_timeout_s, stop, "replay", log)
        except bus.RemoteError as exc:  # e.g. a replay configured with another K
            raise ValueError(f"the replay refused the sample request: {exc}") from exc
        batch, norm, info = decode_batch(msg, self.spec, self.cfg.agent.heads,
                                         self.cfg.batch_size)
        self.agent.set_normalizer(norm["o"], norm["g"])
        return batch, info

    def run(self, stop: threading.Event) -> list[float]:
        """Train cfg.epochs epochs (from self.epoch); returns the success rate per epoch."""
        cfg = self.cfg
        stop_any = bus.AnyEvent(stop, self.stop_requested)
        metrics = MetricsLog(self.run_dir, self.tensorboard, append=self.epoch > 0)
        pending: dict[int, dict[str, Any]] = {}
        written: list[float] = []
        start = time.perf_counter()
        self.publish_weights()
        log.info("learner publishing weights on %s; training %d epochs x %d cycles x %d "
                 "updates", self.keys.policy_weights, cfg.epochs, cfg.n_cycles, cfg.n_batches)
        try:
            while self.epoch < cfg.epochs and not stop_any.is_set():
                t0, updates0 = time.perf_counter(), self.agent.updates
                stats, info = [], {}
                for cycle in range(cfg.n_cycles):
                    for _ in range(cfg.n_batches):
                        batch, info = self._sample(stop_any)
                        stats.append(self.agent.update(batch))
                    self.agent.update_targets()
                    self.version += 1
                    last = cycle == cfg.n_cycles - 1
                    self.publish_weights(self.epoch + 1 if last else 0)
                    self.pub_metrics.put(encode_metrics("learner", "cycle", {
                        "epoch": self.epoch + 1, "cycle": cycle + 1, "version": self.version,
                        "updates": self.agent.updates}))
                dt = time.perf_counter() - t0
                env_steps = int(info.get("inserted", 0)) * self.spec.horizon
                epoch_steps, self._env_steps = env_steps - self._env_steps, env_steps
                row = {
                    "epoch": self.epoch + 1, "env_steps": env_steps,
                    "updates": self.agent.updates, "success_rate": math.nan,
                    "wall_s": round(time.perf_counter() - start, 3),
                    "critic_loss": float(np.mean([s.critic_loss for s in stats])),
                    "actor_loss": float(np.mean([s.actor_loss for s in stats])),
                    "q_mean": float(np.mean([s.q_mean for s in stats])),
                    "her_variance_relabeled": info.get("her_variance_relabeled", math.nan),
                    "her_variance_original": info.get("her_variance_original", math.nan),
                    "env_steps_per_s": round(epoch_steps / dt, 1),
                    "updates_per_s": round((self.agent.updates - updates0) / dt, 2),
                }
                pending[self.epoch + 1] = row
                self.pub_metrics.put(encode_metrics("learner", "epoch", {
                    k: v for k, v in row.items() if k != "success_rate"}))
                self.epoch += 1
                self.save_checkpoint()
                self._flush(pending, metrics, written, wait_s=0.0)
            self._flush(pending, metrics, written,
                        wait_s=self.eval_wait_s if self._evaluator_alive() else 0.0,
                        stop=stop)
        except InterruptedError:
            log.info("learner stopped at epoch %d, version %d", self.epoch, self.version)
        finally:
            self._flush(pending, metrics, written, wait_s=0.0, final=True)
            metrics.close()
        return written

    def _evaluator_alive(self) -> bool:
        try:
            replies = list(self.session.liveliness().get(self.keys.all_alive("evaluator"),
                                                         timeout=1.0))
        except Exception:
            return False
        return any(r.ok is not None for r in replies)

    def _flush(self, pending: dict[int, dict[str, Any]], metrics: MetricsLog,
               written: list[float], wait_s: float, final: bool = False,
               stop: threading.Event | None = None) -> None:
        """Write epoch rows in order as their evaluations arrive (or blank ones at the end)."""
        deadline = time.monotonic() + wait_s
        while pending:
            epoch = min(pending)
            with self._lock:
                success = self._evals.get(epoch)
            if success is None and not final:
                if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                    return
                time.sleep(0.05)
                continue
            row = pending.pop(epoch)
            row["success_rate"] = math.nan if success is None else success
            metrics.write(row)
            written.append(row["success_rate"])
            log.info("epoch %d: success %.3f  env steps %d  updates %d  %.0f steps/s  "
                     "%.1f updates/s", row["epoch"], row["success_rate"], row["env_steps"],
                     row["updates"], row["env_steps_per_s"], row["updates_per_s"])

    def save_checkpoint(self) -> Path:
        path = self.run_dir / "checkpoint.pt"
        tmp = path.with_suffix(".tmp")
        torch.save({"agent": self.agent.state_dict(), "config": to_dict(self.cfg),
                    "spec": self.spec._asdict(), "version": self.version, "epoch": self.epoch,
                    "torch_rng": torch.get_rng_state()}, tmp)
        tmp.replace(path)  # atomic: never half a checkpoint
        return path

    def announce_stop(self) -> None:
        self.pub_control.put(encode_control("stop"))

    def close(self) -> None:
        self._server_stop.set()
        self._server.join(timeout=2.0)
        self.inbox.close()
        bus.undeclare_all([self.pub_policy, self.pub_critic, self.pub_metrics,
                           self.pub_control, self.token])
