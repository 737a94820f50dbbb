"""The acting parts, built alike by `bher train` and by the actor and evaluator services."""

from __future__ import annotations

import numpy as np

from bher.actor.rollout import Role, Rollouts, replicas
from bher.common.config.settings import TrainConfig, rows_for
from bher.common.envs.batch import env_batch
from bher.common.nets.policy import Policy, RowSlots
from bher.common.types import EnvSpec


def row_slots(rows: list[int], cfg: TrainConfig) -> RowSlots:
    """Where rows (the head of each) sit in the run's full layout: head h's replica r at
    h * per_head + r, as `rows_for(all heads)` orders them."""
    per_head = cfg.cycle_episodes() // cfg.agent.heads
    index = [h * per_head + r for h, r in zip(rows, replicas(rows), strict=True)]
    return RowSlots(np.asarray(index, np.int64), cfg.cycle_episodes())


def _rollouts(cfg: TrainConfig, spec: EnvSpec, rows: list[int], workers: int, role: Role,
              slots: RowSlots | None = None) -> Rollouts:
    envs = env_batch(cfg.env, len(rows), workers, cfg.env_packages)
    try:
        return Rollouts(envs, Policy(spec, cfg.agent), rows, cfg.seed, role, slots)
    except BaseException:
        envs.close()  # and its worker processes
        raise


def make_explorer(cfg: TrainConfig, spec: EnvSpec, heads: list[int],
                  workers: int = 1) -> Rollouts:
    """The exploring rollouts of `heads` (each head cycle_episodes / K rows), their env steps
    over `workers` processes, their streams those of their heads."""
    rows = rows_for(heads, cfg)
    return _rollouts(cfg, spec, rows, workers, "explore", row_slots(rows, cfg))


def make_evaluator(cfg: TrainConfig, spec: EnvSpec, workers: int = 1) -> Rollouts:
    """The evaluation: every head's rows, noise-free, on the run's "evaluate" streams."""
    return _rollouts(cfg, spec, rows_for(list(range(cfg.agent.heads)), cfg), workers,
                     "evaluate")
