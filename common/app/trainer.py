"""Algorithm 2 in one process: rollouts by every head, B_o -> B_h by Algorithm 1, one
prioritized minibatch per head and a batched update, evaluation after every epoch.

`train(cfg)` writes a run directory: config.toml (the resolved configuration and library
versions), metrics.csv (one row per epoch) and checkpoint.pt (the final agent).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from bher.actor.rollout import RolloutWorker
from bher.common.config.settings import TrainConfig, resolve, rows_for, save_toml, to_dict
from bher.common.envs.registry import env_spec, make_env
from bher.common.nets.device import resolve_device
from bher.common.nets.policy import Policy
from bher.common.rundir import library_versions, seed_everything
from bher.common.types import Transitions
from bher.learner.ddpg import MultiHeadDDPG
from bher.learner.metrics import MetricsLog
from bher.replay.core import ReplayCore
from bher.replay.scorer import score


@dataclass
class RunResult:
    run_dir: Path
    success_rates: list[float]
    agent: MultiHeadDDPG


class SyncTrainer:
    """Holds the pieces of one synchronous run; `run()` executes Algorithm 2."""

    def __init__(self, cfg: TrainConfig, progress: bool = True, verbose: bool = True,
                 tensorboard: bool = True) -> None:
        cfg = copy.deepcopy(cfg)
        self.progress, self.verbose, self.tensorboard = progress, verbose, tensorboard
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        seed_everything(cfg.seed)
        # one row per episode of a cycle: every head plays cycle_episodes / K of them
        heads = rows_for(list(range(cfg.agent.heads)), cfg)
        envs = [make_env(cfg.env) for _ in heads]
        eval_envs = [make_env(cfg.env) for _ in heads]
        self.spec = env_spec(envs[0])
        self.cfg = cfg = resolve(cfg, self.spec.horizon)
        device = resolve_device(cfg.agent.device)
        self.agent = MultiHeadDDPG(self.spec, cfg.agent, cfg.gamma(self.spec.horizon), device)
        self.policy = Policy(self.spec, cfg.agent)
        self.explorer = RolloutWorker(envs, self.policy, heads, seed=cfg.seed)
        self.evaluator = RolloutWorker(eval_envs, self.policy, heads, seed=cfg.seed + 10_000)
        self.rng = np.random.default_rng(cfg.seed)
        self.replay = ReplayCore(cfg, self.spec, envs[0].compute_reward, self.rng)
        self.run_dir = cfg.run_dir()

    def _sync_policy(self) -> None:
        self.policy.load_weights(self.agent.actor_state(), self.agent.norm_state(),
                                 self.agent.updates)

    def _score(self, tr: Transitions) -> np.ndarray:
        return score(self.agent.critic, self.agent.norm, tr, self.agent.device)

    def run(self, until_success: float | None = None) -> RunResult:
        """Train for cfg.epochs epochs, or stop after the first epoch whose evaluation success
        reaches `until_success`."""
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_toml(cfg, self.run_dir / "config.toml", {"versions": library_versions()})
        metrics = MetricsLog(self.run_dir, tensorboard=self.tensorboard)
        start = time.perf_counter()
        rates: list[float] = []
        self._random_init()
        try:
            for epoch in range(cfg.epochs):
                row = self._epoch(epoch, start)
                metrics.write(row)
                rates.append(row["success_rate"])
                if until_success is not None and row["success_rate"] >= until_success:
                    break
        finally:
            metrics.close()
        self.save_checkpoint(self.run_dir / "checkpoint.pt")
        self.explorer.close()
        self.evaluator.close()
        return RunResult(self.run_dir, rates, self.agent)

    def _random_init(self) -> None:
        """The authors' random_init: episodes of random actions into B_o before training (as
        many rounds of one episode per row as fit in cfg.random_init, at least one)."""
        if not self.cfg.random_init:
            return
        rounds = max(1, self.cfg.random_init // len(self.explorer.envs))
        for _ in range(rounds):
            self.replay.insert(self.explorer.generate(explore=True, random_actions=True))
        self.agent.set_normalizer(self.replay.o_stats.state_dict(),
                                  self.replay.g_stats.state_dict())

    def _epoch(self, epoch: int, start: float) -> dict[str, float]:
        cfg, agent = self.cfg, self.agent
        steps0, updates0, t0 = self.explorer.steps, agent.updates, time.perf_counter()
        stats, train_success = [], []
        bar = tqdm(range(cfg.n_cycles), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="cycle",
                   disable=not self.progress, leave=True, dynamic_ncols=True)
        for _ in bar:
            # Lines 4-12: every head plays one exploratory episode into B_o.
            self._sync_policy()
            episodes = self.explorer.generate(explore=True)
            train_success.append(float(episodes.success.mean()))
            self.replay.insert(episodes)
            agent.set_normalizer(self.replay.o_stats.state_dict(), self.replay.g_stats.state_dict())
            # Line 13: Algorithm 1 moves relabeled, variance-scored transitions into B_h.
            self.replay.refill(self._score)
            # Lines 14-17: each head its own prioritized minibatch, all heads in one step.
            for _ in range(cfg.n_batches):
                stats.append(agent.update(self.replay.sample(cfg.agent.heads, cfg.batch_size)))
            agent.update_targets()
            dt = time.perf_counter() - t0
            bar.set_postfix(steps_s=f"{(self.explorer.steps - steps0) / dt:.0f}",
                            upd_s=f"{(agent.updates - updates0) / dt:.1f}")
        train_dt = time.perf_counter() - t0
        # Line 19: every head, noise-free; success at the last step.
        self._sync_policy()
        success = self.evaluator.evaluate(cfg.n_test_rollouts)
        rel, orig = self.replay.her.variance_by_origin()
        row = {
            "epoch": epoch + 1, "env_steps": self.explorer.steps, "updates": agent.updates,
            "success_rate": float(success), "wall_s": round(time.perf_counter() - start, 3),
            "train_success_rate": float(np.mean(train_success)),
            "critic_loss": float(np.mean([s.critic_loss for s in stats])) if stats else 0.0,
            "actor_loss": float(np.mean([s.actor_loss for s in stats])) if stats else 0.0,
            "q_mean": float(np.mean([s.q_mean for s in stats])) if stats else 0.0,
            "her_variance_relabeled": rel, "her_variance_original": orig,
            "env_steps_per_s": round((self.explorer.steps - steps0) / train_dt, 1),
            "updates_per_s": round((agent.updates - updates0) / train_dt, 2),
        }
        if self.verbose:
            tqdm.write(f"epoch {epoch + 1}: success {success:.3f}  env steps {row['env_steps']}  "
                       f"updates {row['updates']}  {row['env_steps_per_s']:.0f} steps/s  "
                       f"{row['updates_per_s']:.1f} updates/s")
        return row

    def save_checkpoint(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save({"agent": self.agent.state_dict(), "config": to_dict(self.cfg),
                    "spec": self.spec._asdict()}, tmp)
        tmp.replace(path)  # atomic: a reader never sees half a checkpoint


def train(cfg: TrainConfig, progress: bool = True, verbose: bool = True) -> RunResult:
    return SyncTrainer(cfg, progress, verbose).run()
