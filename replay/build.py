"""The replay's parts, built alike by `bher train` and by the replay service."""

from __future__ import annotations

import torch

from bher.common.config.settings import TrainConfig
from bher.common.envs.registry import RewardFn
from bher.common.types import EnvSpec
from bher.replay.core import ReplayCore
from bher.replay.scorer import VarianceScorer


def make_replay(cfg: TrainConfig, spec: EnvSpec, reward_fn: RewardFn,
                device: torch.device | str = "cpu") -> tuple[ReplayCore, VarianceScorer]:
    """B_o and B_h with their generators (the run's "replay" streams), and the scorer: the
    critic as the learner last gave it, under this replay's own input statistics."""
    core = ReplayCore(cfg, spec, reward_fn, cfg.seed)
    return core, VarianceScorer(spec, cfg.agent, (core.o_stats, core.g_stats), device)
