"""The learner's parts, built alike by `bher train` and by the learner service."""

from __future__ import annotations

import torch

from bher.common.config.settings import TrainConfig
from bher.common.streams import stream_int
from bher.common.types import EnvSpec
from bher.learner.ddpg import MultiHeadDDPG
from bher.learner.loop import LearnerLoop


def make_learner(cfg: TrainConfig, spec: EnvSpec,
                 device: torch.device | str = "cpu") -> LearnerLoop:
    """The agent, initialized from the run's ("learner", "init") stream, in its loop.

    The networks draw their initial weights from torch's CPU generator (nn.init and
    `uniform_` take no generator of ours), so it is seeded from that stream inside
    `fork_rng`, which puts the caller's generator state back afterwards: the same weights,
    bit for bit, and no torch RNG seeded as a side effect. They are made on the CPU and moved
    to `device` afterwards, so no CUDA generator is drawn from (devices=[])."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(stream_int(cfg.seed, "learner", "init"))
        agent = MultiHeadDDPG(spec, cfg.agent, cfg.gamma(spec.horizon), torch.device(device))
    return LearnerLoop(agent, cfg, spec.horizon)
