"""Algorithm 2 in one process: rollouts by every head, B_o -> B_h by Algorithm 1, one
prioritized minibatch per head and a batched update, evaluation after every epoch.

`train(cfg)` writes a run directory: config.toml (the resolved configuration and library
versions), metrics.csv (one row per epoch) and checkpoint.pt (the final agent).
"""

from __future__ import annotations

import contextlib
import copy
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import torch
from tqdm import tqdm

from bher.actor.rollout import RolloutWorker
from bher.common.config.settings import TrainConfig, resolve, rows_for, save_toml
from bher.common.envs.base import GoalEnv, env_spec
from bher.common.envs.batch import EnvBatch, LocalEnvs, WorkerEnvs, env_batch
from bher.common.nets.device import resolve_device
from bher.common.nets.policy import Policy
from bher.common.rundir import derived_seed, library_versions, seed_everything
from bher.common.types import Transitions
from bher.learner.checkpoint import save_checkpoint
from bher.learner.ddpg import MultiHeadDDPG
from bher.learner.loop import LearnerLoop, Sample
from bher.learner.metrics import MetricsLog
from bher.replay.core import ReplayCore
from bher.replay.scorer import score


@dataclass
class RunResult:
    run_dir: Path
    success_rates: list[float]
    agent: MultiHeadDDPG


class LocalReplay:
    """The learner's replay client in one process: the `ReplayCore` itself, no copies."""

    def __init__(self, core: ReplayCore) -> None:
        self.core = core

    def sample(self, heads: int, batch_size: int) -> Sample:
        return Sample(self.core.sample(heads, batch_size), self.core.o_stats.state_dict(),
                      self.core.g_stats.state_dict(), self.core.info())


class SyncTrainer:
    """The parts of one synchronous run, assembled; `run()` executes Algorithm 2: the rollouts
    and the replay here, the learner's cycle and epoch row in `LearnerLoop`."""

    def __init__(self, cfg: TrainConfig, progress: bool = True, verbose: bool = True,
                 tensorboard: bool = True) -> None:
        cfg = copy.deepcopy(cfg)
        self.progress, self.verbose, self.tensorboard = progress, verbose, tensorboard
        if cfg.torch_threads:
            torch.set_num_threads(cfg.torch_threads)
        seed_everything(cfg.seed)
        # one row per episode of a cycle: every head plays cycle_episodes / K of them
        heads = rows_for(list(range(cfg.agent.heads)), cfg)
        self._env_workers = cfg.env_workers_for(len(heads))
        envs, eval_envs = _make_envs(cfg, len(heads), self._env_workers)
        try:
            reward_env = _reward_env(envs)
            self.spec = env_spec(reward_env)
            self.cfg = cfg = resolve(cfg, self.spec.horizon)
            device = resolve_device(cfg.agent.device)
            self.agent = MultiHeadDDPG(self.spec, cfg.agent, cfg.gamma(self.spec.horizon), device)
            self.learner = LearnerLoop(self.agent, cfg, self.spec.horizon)
            self.policy = Policy(self.spec, cfg.agent)
            self.explorer = RolloutWorker(envs, self.policy, heads,
                                          seed=derived_seed(cfg.seed, "explore"))
            self.evaluator = RolloutWorker(eval_envs, self.policy, heads,
                                           seed=derived_seed(cfg.seed, "evaluate"))
            self.rng = np.random.default_rng(derived_seed(cfg.seed, "explore"))
            self.replay = ReplayCore(cfg, self.spec, reward_env.compute_reward, self.rng)
        except BaseException:  # stop any env worker processes
            for batch in (envs, eval_envs):
                batch.close()
            raise
        self.run_dir = cfg.run_dir()

    @contextlib.contextmanager
    def _acting(self) -> Iterator[None]:
        """Rollouts with env worker processes run the policy on one torch thread: a second
        one spins between the policy's small matmuls, on a core a worker needs."""
        threads = torch.get_num_threads()
        if self._env_workers > 1:
            torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(threads)

    def _sync_policy(self) -> None:
        self.policy.load_weights(self.agent.actor_state(), self.agent.norm_state(),
                                 self.learner.version)

    def _score(self, tr: Transitions) -> np.ndarray:
        return score(self.agent.critic, self.agent.norm, tr, self.agent.device,
                     self.cfg.agent.precision)

    def run(self, until_success: float | None = None) -> RunResult:
        """Train for cfg.epochs epochs, or stop after the first epoch whose evaluation success
        reaches `until_success`."""
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_toml(cfg, self.run_dir / "config.toml", {"versions": library_versions()})
        metrics = MetricsLog(self.run_dir, tensorboard=self.tensorboard)
        start = time.perf_counter()
        rates: list[float] = []
        try:
            self._random_init()
            for epoch in range(cfg.epochs):
                row = self._epoch(epoch, start)
                metrics.write(row)
                rates.append(row["success_rate"])
                if until_success is not None and row["success_rate"] >= until_success:
                    break
        finally:
            try:
                self.close()
            finally:
                metrics.close()
        self.save_checkpoint(self.run_dir / "checkpoint.pt", time.perf_counter() - start)
        return RunResult(self.run_dir, rates, self.agent)

    def close(self) -> None:
        """Close the environments (and stop their worker processes, if any)."""
        self.explorer.close()
        self.evaluator.close()

    def _random_init(self) -> None:
        """The authors' random_init: episodes of random actions into B_o before training (as
        many rounds of one episode per row as fit in cfg.random_init, at least one)."""
        for _ in range(self.cfg.warmup_rounds()):
            with self._acting():
                episodes = self.explorer.generate(explore=True, random_actions=True)
            self.replay.insert(episodes, refill_credit=False)
        self.agent.set_normalizer(self.replay.o_stats.state_dict(),
                                  self.replay.g_stats.state_dict())

    def _epoch(self, epoch: int, start: float) -> dict[str, float]:
        cfg, agent, replay = self.cfg, self.agent, LocalReplay(self.replay)
        bar = tqdm(range(cfg.n_cycles), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="cycle",
                   disable=not self.progress, leave=True, dynamic_ncols=True)
        steps0, updates0, t0 = self.explorer.steps, agent.updates, time.perf_counter()
        self.learner.start_epoch(self.replay.info())  # the last evaluation's time not counted
        for _ in bar:
            # Lines 4-12: every head plays one exploratory episode into B_o.
            self._sync_policy()
            with self._acting():
                episodes = self.explorer.generate(explore=True)
            self.replay.insert(episodes)
            # Line 13: Algorithm 1 moves relabeled, variance-scored transitions into B_h,
            # scored under the statistics that now include the new episodes.
            agent.set_normalizer(self.replay.o_stats.state_dict(), self.replay.g_stats.state_dict())
            self.replay.refill_if_due(self._score)
            # Lines 14-18: each head its own prioritized minibatch, updates, targets.
            self.learner.cycle(replay)
            dt = time.perf_counter() - t0
            bar.set_postfix(steps_s=f"{(self.explorer.steps - steps0) / dt:.0f}",
                            upd_s=f"{(agent.updates - updates0) / dt:.1f}")
        row = self.learner.end_epoch(time.perf_counter() - start)
        # Line 19: every head, noise-free; success at the last step.
        self._sync_policy()
        with self._acting():
            row["success_rate"] = float(self.evaluator.evaluate(cfg.n_test_rollouts))
        if self.verbose:
            tqdm.write(f"epoch {epoch + 1}: success {row['success_rate']:.3f}  env steps "
                       f"{row['env_steps']}  updates {row['updates']}  "
                       f"{row['env_steps_per_s']:.0f} steps/s  "
                       f"{row['updates_per_s']:.1f} updates/s")
        return row

    def save_checkpoint(self, path: Path, wall_s: float = 0.0) -> None:
        save_checkpoint(path, self.learner, self.cfg, self.spec, wall_s=wall_s)


def _make_envs(cfg: TrainConfig, rows: int, workers: int) -> tuple[EnvBatch, EnvBatch]:
    """The exploring and the evaluating rows' environments, each over `workers` processes
    (`env_batch`: the first share of the rows in this one)."""
    batches: list[EnvBatch] = []
    try:
        for _ in range(2):
            batches.append(env_batch(cfg.env, rows, workers, cfg.env_packages))
    except BaseException:
        for batch in batches:
            batch.close()
        raise
    return batches[0], batches[1]


def _reward_env(batch: EnvBatch) -> GoalEnv:
    """The environment whose compute_reward (a pure function of the goals) the replay calls:
    one that the exploring rollout keeps in this process."""
    env = batch.envs[0] if isinstance(batch, LocalEnvs) else cast(WorkerEnvs, batch).local_env
    if env is None:
        raise ValueError("the exploring rollout keeps no environment in this process")
    return env


def train(cfg: TrainConfig, progress: bool = True, verbose: bool = True) -> RunResult:
    return SyncTrainer(cfg, progress, verbose).run()
