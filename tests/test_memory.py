"""The documented memory formula matches what the replay and the learner really allocate."""

import numpy as np

from bher.common.app.trainer import resolve
from bher.common.config import memory
from bher.common.config.settings import build_config
from bher.common.types import EnvSpec
from bher.learner.ddpg import MultiHeadDDPG
from bher.replay.core import ReplayCore


def test_formula_matches_allocations() -> None:
    spec = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)
    cfg = resolve(build_config("FetchReach", overrides={"replay": {"buffer_size": 100_000}}), 50)
    core = ReplayCore(cfg, spec, lambda a, g: np.zeros(a.shape[:-1]), np.random.default_rng(0))
    b = core.original
    real_o = b.o.nbytes + b.ag.nbytes + b.g.nbytes + b.u.nbytes + core.energy.nbytes
    assert memory.original_buffer_bytes(cfg, spec) == real_o
    h = core.her
    real_h = sum(getattr(h, n).nbytes for n in ("o", "g", "u", "r", "o2", "relabeled",
                                                  "variance"))
    assert memory.her_buffer_bytes(cfg, spec) == real_h
    agent = MultiHeadDDPG(spec, cfg.agent, 0.98)
    n_params = sum(p.numel() for p in agent.actor.parameters()) + sum(
        p.numel() for p in agent.critic.parameters())
    assert memory.learner_bytes(cfg, spec) == 4 * 4 * n_params
