"""What a run's buffers and networks take, from its configuration alone (docs/operations.md).

The replay's arrays are allocated in full at start, so its resident memory does not grow while
it fills; the estimates below are exact for those arrays.
"""

from __future__ import annotations

from bher.common.config.settings import TrainConfig
from bher.common.types import EnvSpec

F32 = 4


def original_buffer_bytes(cfg: TrainConfig, spec: EnvSpec) -> int:
    """B_o: buffer_size // T episodes of (T+1)(obs+goal) + T(goal+act) float32, + a float64
    energy per episode where episodes are drawn by energy (HEREBP)."""
    t, o, g, a = spec.horizon, spec.obs_dim, spec.goal_dim, spec.act_dim
    episodes = max(1, cfg.replay.buffer_size // t)
    energy = 8 if cfg.replay.episode_priority == "energy" else 0
    return episodes * (((t + 1) * (o + g) + t * (g + a)) * F32 + energy)


def her_buffer_bytes(cfg: TrainConfig, spec: EnvSpec) -> int:
    """B_h: her_buffer_size transitions of (2 obs + goal + act + 1) float32, a float64
    variance and a bool."""
    o, g, a = spec.obs_dim, spec.goal_dim, spec.act_dim
    return cfg.her_buffer_size() * ((2 * o + g + a + 1) * F32 + 8 + 1)


def network_params(cfg: TrainConfig, spec: EnvSpec, n_in: int, n_out: int) -> int:
    h, s, k = cfg.agent.hidden, cfg.agent.shared_layers, cfg.agent.heads
    trunk = (n_in * h + h) + max(0, s - 1) * (h * h + h) if s else 0
    width = h if s else n_in
    heads = k * ((width * h + h) + (h * n_out + n_out))
    return trunk + heads


def learner_bytes(cfg: TrainConfig, spec: EnvSpec) -> int:
    """Actor and critic, each as main + target + two Adam moments (4 copies), float32."""
    o, g, a = spec.obs_dim, spec.goal_dim, spec.act_dim
    params = network_params(cfg, spec, o + g, a) + network_params(cfg, spec, o + g + a, 1)
    return 4 * params * F32


def summary(cfg: TrainConfig, spec: EnvSpec) -> str:
    mb = 1 / 1e6
    return (f"B_o {original_buffer_bytes(cfg, spec) * mb:.1f} MB, "
            f"B_h {her_buffer_bytes(cfg, spec) * mb:.1f} MB, "
            f"networks+optimizers {learner_bytes(cfg, spec) * mb:.1f} MB")
