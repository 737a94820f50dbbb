"""Algorithm 2's learner side, written once: per cycle n_batches prioritized minibatches (one per
head) and updates, then the target networks and a new policy version; per epoch one metrics row.

`bher train` (one process) and `bher-learner` (on the bus) both run `LearnerLoop.run`. They
differ only in the replay client they hand it (the in-process replay, which plays each cycle's
episodes when its first minibatch is asked for, or the replay service over Zenoh) and in their
hooks: what publishing a cycle's weights and closing an epoch mean to them. Pure algorithm: no
bus, no files.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import torch

from bher.common.config.settings import TrainConfig
from bher.common.types import Batch
from bher.learner.ddpg import MultiHeadDDPG, UpdateStats


class Sample(NamedTuple):
    """One minibatch per head, the replay's input statistics (None where they did not change
    since the last ones the learner took: they travel one way, only when they change), and
    its counters."""

    batch: Batch
    o_stats: dict[str, Any] | None  # Normalizer.state_dict() of the observations
    g_stats: dict[str, Any] | None  # ... and of the goals
    info: dict[str, float]  # "inserted" and "succeeded" (episodes, cumulative), variances, ...


class ReplayClient(Protocol):
    """Where the learner's minibatches come from."""

    def sample(self, heads: int, batch_size: int) -> Sample:
        """One prioritized minibatch per head; may block until the replay allows it."""
        ...


class LearnerLoop:
    """The learner's cycles and epochs over any `ReplayClient`.

    `version` counts completed cycles: the weights published after cycle c carry version c, and
    0 is the untrained start. A cycle interrupted between updates resumes where it stopped
    (`batches_done`), so a checkpoint taken mid-cycle continues exactly.
    """

    def __init__(self, agent: MultiHeadDDPG, cfg: TrainConfig, horizon: int) -> None:
        self.agent, self.cfg, self.horizon = agent, cfg, horizon
        self.version = 0
        self.batches_done = 0
        self._stats: list[UpdateStats] = []
        self._info: dict[str, float] = {}
        # the replay's counters and the clock at the start of the current epoch
        self._inserted0, self._succeeded0 = 0, 0.0
        self._cells0 = 0
        self._t0, self._updates0 = time.perf_counter(), 0

    @property
    def epoch(self) -> int:
        """Completed epochs."""
        return self.version // self.cfg.n_cycles

    @property
    def info(self) -> dict[str, float]:
        """The replay's counters with the latest minibatch."""
        return self._info

    def restart_clock(self) -> None:
        """Count the epoch's time and update rate from here (e.g. after an evaluation)."""
        self._t0, self._updates0 = time.perf_counter(), self.agent.updates

    def start_epoch(self, info: dict[str, float]) -> None:
        """Count the epoch's episodes and time from here (e.g. after warm-up episodes)."""
        self._inserted0 = int(info.get("inserted", 0))
        self._succeeded0 = float(info.get("succeeded", 0.0))
        self._cells0 = int(info.get("goal_cells", 0))
        self._t0, self._updates0 = time.perf_counter(), self.agent.updates

    def run(self, replay: ReplayClient, *, on_cycle: Callable[[bool], None],
            on_epoch: Callable[[dict[str, float]], None], stop: Callable[[], bool],
            wall_s: Callable[[], float]) -> None:
        """Algorithm 2's loop from the current version to cfg.epochs epochs: per cycle the
        updates (`cycle`), then `on_cycle(closes_epoch)` (publish the cycle's weights); per
        epoch its metrics row (`end_epoch`, wall time from `wall_s`) to `on_epoch`. `stop`
        is asked before every cycle."""
        total = self.cfg.epochs * self.cfg.n_cycles
        while self.version < total and not stop():
            closes = self.cycle(replay)
            on_cycle(closes)
            if closes:
                on_epoch(self.end_epoch(wall_s()))

    def cycle(self, replay: ReplayClient) -> bool:
        """The rest of the current cycle (Algorithm 2, lines 14-18): updates, targets,
        version + 1. True when this cycle closed an epoch."""
        cfg, agent = self.cfg, self.agent
        while self.batches_done < cfg.n_batches:
            sample = replay.sample(cfg.agent.heads, cfg.batch_size)
            if sample.o_stats is not None and sample.g_stats is not None:
                agent.set_normalizer(sample.o_stats, sample.g_stats)
            self._stats.append(agent.update(sample.batch))
            self._info = sample.info
            self.batches_done += 1
        agent.update_targets()
        self.version += 1
        self.batches_done = 0
        return self.version % cfg.n_cycles == 0

    def end_epoch(self, wall_s: float) -> dict[str, float]:
        """The metrics row of the epoch just closed, its success rate NaN until an evaluation
        fills it; starts counting the next epoch."""
        info, stats = self._info, self._stats
        dt = max(time.perf_counter() - self._t0, 1e-9)
        inserted = int(info.get("inserted", self._inserted0))
        succeeded = float(info.get("succeeded", self._succeeded0))
        episodes = inserted - self._inserted0

        means = dict(zip(UpdateStats._fields, torch.stack(
            [torch.stack(list(s)) for s in stats]).mean(dim=0).tolist() if stats
            else [math.nan] * len(UpdateStats._fields), strict=True))  # one device sync

        warmup = int(info.get("warmup_inserted", 0))  # random_init episodes: env steps too
        row = {
            "epoch": self.epoch, "env_steps": (inserted + warmup) * self.horizon,
            "updates": self.agent.updates, "success_rate": math.nan,
            "wall_s": round(wall_s, 3),
            "train_success_rate": (succeeded - self._succeeded0) / episodes if episodes
            else math.nan,
            "critic_loss": means["critic_loss"], "actor_loss": means["actor_loss"],
            "q_mean": means["q_mean"],
            "her_variance_relabeled": float(info.get("her_variance_relabeled", math.nan)),
            "her_variance_original": float(info.get("her_variance_original", math.nan)),
            "env_steps_per_s": round(episodes * self.horizon / dt, 1),
            "updates_per_s": round((self.agent.updates - self._updates0) / dt, 2),
            # Appendix D: goal-space cells the exploration episodes reached, in all and anew
            "goal_cells": info.get("goal_cells", math.nan),
            "goal_cells_new": info.get("goal_cells", math.nan) - self._cells0,
        }
        self._stats = []
        self.start_epoch(info)
        return row

    # -- checkpoints: one format for both runners ------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict(), "version": self.version,
                "batches_done": self.batches_done, "epoch": self.epoch,
                "inserted": self._inserted0, "succeeded": self._succeeded0,
                "goal_cells": self._cells0}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.agent.load_state_dict(state["agent"])
        self.version, self.batches_done = int(state["version"]), int(state["batches_done"])
        # checkpoints before the counters were shared kept env steps only
        inserted = state.get("inserted", int(state.get("env_steps", 0)) // self.horizon)
        self.start_epoch({"inserted": inserted, "succeeded": state.get("succeeded", 0.0),
                          "goal_cells": state.get("goal_cells", 0)})
