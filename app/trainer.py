"""Algorithm 2 in one process: the parts the services are built from (the same builders),
wired without a bus.

The learner's loop asks its replay for minibatches; here its client is `InProcessReplay`, over
the same lock-step `Replay` (bher.replay.replay) that `bher-replay --sync` puts on the bus: when
the replay says a minibatch must wait, the client plays the next cycle's episodes with every
head (lines 4-12) and offers them, as the replay service waits for the actors' episodes; the
replay's own rule stores the round and refills B_h (line 13) with the critic the round was
played with. Publishing a cycle's weights is loading them into the explorer's policy and
offering the critic to the replay; closing an epoch is evaluating every head noise-free
(line 19) and writing the row.

`train(cfg)` writes a run directory: config.toml (the resolved configuration, library versions
and the code's commit), metrics.csv (one row per epoch) and checkpoint.pt (the final agent).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from bher.actor.build import make_evaluator, make_explorer
from bher.actor.rollout import Rollouts
from bher.app.progress import EpochProgress
from bher.common.bus.messages import InsertRequest
from bher.common.config.record import prepare_run_dir
from bher.common.config.run import resolve_run
from bher.common.config.settings import TrainConfig, rows_for
from bher.common.envs.registry import reward_fn
from bher.common.metrics import MetricsLog, epoch_line
from bher.common.types import Episodes
from bher.learner.build import make_learner
from bher.learner.checkpoint import save_checkpoint
from bher.learner.ddpg import MultiHeadDDPG
from bher.learner.loop import Sample
from bher.replay.replay import Admit, Replay


@dataclass
class RunResult:
    run_dir: Path
    success_rates: list[float]
    agent: MultiHeadDDPG


class InProcessReplay:
    """The learner's replay client in one process: the lock-step `Replay` itself, no copies.
    A minibatch the replay holds back (its cycle's episodes are not in) first plays the cycle
    (`play_cycle`)."""

    def __init__(self, replay: Replay, play_cycle: Callable[[], None]) -> None:
        self.replay, self.play_cycle = replay, play_cycle

    def sample(self, heads: int, batch_size: int) -> Sample:
        for _ in range(2):
            drawn = self.replay.sample(heads, batch_size, learner="local")
            if drawn is not None:
                batch, info = drawn
                return Sample(batch, *self.replay.norm_state(), info)
            self.play_cycle()
        raise RuntimeError("the replay holds back a minibatch after a whole cycle was played")


class Inserts:
    """In-process inserts as the replay admits them: one actor, numbered in order."""

    def __init__(self, replay: Replay, heads: list[int]) -> None:
        self.replay, self.heads, self.seq = replay, heads, 0

    def offer(self, episodes: Episodes, version: int, warmup: bool = False) -> None:
        req = InsertRequest("local", "local", self.seq, self.heads, episodes, version, warmup)
        verdict = self.replay.admit(req)
        if verdict is not Admit.STORE:
            raise RuntimeError(f"the in-process replay refused a cycle's episodes: {verdict}")
        self.replay.store(req)
        self.seq += 1


class SyncTrainer:
    """The parts of one synchronous run, built as the services build theirs and wired in one
    process; `run()` executes Algorithm 2 through the learner's loop."""

    def __init__(self, cfg: TrainConfig, progress: bool = True, verbose: bool = True,
                 tensorboard: bool = True) -> None:
        run = resolve_run(cfg)  # a copy: `cfg` stays the caller's as it was
        self.progress, self.verbose, self.tensorboard = progress, verbose, tensorboard
        run.set_threads()  # bher train: this process is the run's only one
        self.cfg = cfg = run.cfg
        self.spec, self.run_dir, device = run.spec, run.run_dir, run.device
        heads = list(range(cfg.agent.heads))
        self._env_workers = cfg.env_workers_for(cfg.cycle_episodes())
        self.learner = make_learner(cfg, self.spec, device)
        self.agent = self.learner.agent
        self.explorer = make_explorer(cfg, self.spec, heads, self._env_workers)
        try:
            self.evaluator = make_evaluator(cfg, self.spec, self._env_workers)
        except BaseException:
            self.explorer.close()
            raise
        try:
            reward = reward_fn(cfg.env, packages=cfg.env_packages)
            # lock-step (tolerance 0): exactly Algorithm 2, as `bher run --sync`
            self.replay = Replay(cfg, self.spec, reward, tolerance=0, device=device)
            self.inserts = Inserts(self.replay, rows_for(heads, cfg))
        except BaseException:  # stop any env worker processes
            self.close()
            raise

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

    def _publish(self, worker: Rollouts) -> None:
        """What the learner's publication is on the bus: its weights into a policy."""
        worker.policy.load_weights(self.agent.actor_state(), self.agent.norm_state(),
                                   self.learner.version)

    def _play_cycle(self) -> None:
        """Algorithm 2, lines 4-13: every head plays one exploratory episode (per row) into
        B_o; the replay moves relabeled, variance-scored transitions into B_h (Algorithm 1),
        scored by the critic of the weights the episodes were played with, as the replay
        service takes the critic the learner publishes with them."""
        self.replay.offer_critic(self.agent.critic_state(), self.learner.version)
        with self._acting():
            episodes = self.explorer.generate(explore=True)
        self.inserts.offer(episodes, self.learner.version)

    def run(self, until_success: float | None = None) -> RunResult:
        """Train for cfg.epochs epochs, or stop after the first epoch whose evaluation success
        reaches `until_success`."""
        cfg = self.cfg
        prepare_run_dir(cfg, self.run_dir)
        metrics = MetricsLog(self.run_dir, tensorboard=self.tensorboard)
        start = time.perf_counter()
        rates: list[float] = []
        replay = InProcessReplay(self.replay, self._play_cycle)
        progress = EpochProgress(cfg.epochs, cfg.n_cycles, enabled=self.progress)
        done = [False]

        def on_cycle(closes: bool) -> None:
            self._publish(self.explorer)
            # the loop counts a closing cycle's epoch as done already
            progress.cycle(self.learner.epoch + (0 if closes else 1))

        def on_epoch(row: dict[str, float]) -> None:
            # Line 19: every head, noise-free; success at the last step.
            self._publish(self.evaluator)
            with self._acting():
                row["success_rate"] = float(self.evaluator.evaluate(cfg.n_test_rollouts))
            if self.verbose:
                progress.write(epoch_line(row))
            metrics.write(row)
            rates.append(row["success_rate"])
            done[0] = until_success is not None and row["success_rate"] >= until_success
            self.learner.restart_clock()  # the evaluation's time is not the next epoch's
            if not done[0] and self.learner.epoch < cfg.epochs:
                progress.open(self.learner.epoch + 1)

        try:
            # The authors' random_init: episodes of random actions into B_o before training,
            # whose statistics the first policy episodes act under.
            for episodes in self.explorer.warmup(cfg.warmup_rounds()):
                self.inserts.offer(episodes, 0, warmup=True)
            self.agent.set_normalizer(*self.replay.norm_state())
            self._publish(self.explorer)
            self.learner.restart_clock()
            progress.open(self.learner.epoch + 1)
            self.learner.run(replay, on_cycle=on_cycle, on_epoch=on_epoch,
                             stop=lambda: done[0],
                             wall_s=lambda: time.perf_counter() - start)
        finally:
            try:
                progress.close()
                self.close()
            finally:
                metrics.close()
        self.save_checkpoint(self.run_dir / "checkpoint.pt", time.perf_counter() - start)
        return RunResult(self.run_dir, rates, self.agent)

    def close(self) -> None:
        """Close the environments (and stop their worker processes, if any)."""
        self.explorer.close()
        self.evaluator.close()

    def save_checkpoint(self, path: Path, wall_s: float = 0.0) -> None:
        save_checkpoint(path, self.learner, self.cfg, self.spec, wall_s=wall_s)


def train(cfg: TrainConfig, progress: bool = True, verbose: bool = True) -> RunResult:
    return SyncTrainer(cfg, progress, verbose).run()
