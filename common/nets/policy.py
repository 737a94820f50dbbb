"""The acting side of the agent: the multi-head actor with its normalizer, on the CPU.

Used by the synchronous trainer's rollouts and by the actor processes; it is loaded from the
weights the learner publishes (`load_weights`), so it never trains.
"""

from __future__ import annotations

import numpy as np
import torch

from bher.common.config.settings import AgentConfig
from bher.common.nets.networks import Actor, Critic, InputNorm
from bher.common.types import EnvSpec


def make_actor(spec: EnvSpec, cfg: AgentConfig) -> Actor:
    return Actor(spec.obs_dim, spec.goal_dim, spec.act_dim, spec.max_u, cfg.heads, cfg.hidden,
                 cfg.shared_layers, cfg.trunk, cfg.init)


def make_critic(spec: EnvSpec, cfg: AgentConfig) -> Critic:
    return Critic(spec.obs_dim, spec.goal_dim, spec.act_dim, spec.max_u, cfg.heads, cfg.hidden,
                  cfg.shared_layers, cfg.trunk, cfg.init)


def make_norm(spec: EnvSpec, cfg: AgentConfig) -> InputNorm:
    return InputNorm(spec.obs_dim, spec.goal_dim, cfg.clip_obs, cfg.norm_clip)


class Policy:
    def __init__(self, spec: EnvSpec, cfg: AgentConfig) -> None:
        self.spec, self.cfg = spec, cfg
        self.actor = make_actor(spec, cfg)
        self.norm = make_norm(spec, cfg)
        self.version = -1
        # each row's head weights, gathered once per weights and row layout, not every step
        self._rows: tuple[bytes, tuple[torch.Tensor, ...]] | None = None

    def load_weights(self, actor_state: dict[str, torch.Tensor],
                     norm_state: dict[str, torch.Tensor], version: int) -> None:
        self.actor.load_state_dict(actor_state)
        self.norm.load_state_dict(norm_state)
        self.version = version
        self._rows = None

    def _row_weights(self, heads: np.ndarray) -> tuple[torch.Tensor, ...]:
        key = np.ascontiguousarray(heads, np.int64).tobytes()
        if self._rows is None or self._rows[0] != key:
            h = torch.as_tensor(np.frombuffer(key, np.int64).copy())
            hid, out = self.actor.net.head_hidden, self.actor.net.head_out
            self._rows = (key, tuple(t.detach()[h] for t in (hid.weight, hid.bias, out.weight,
                                                              out.bias)))
        return self._rows[1]

    @torch.no_grad()
    def greedy(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray) -> np.ndarray:
        """Noise-free action of head heads[i] for row i: [n, act_dim]."""
        x = self.norm(torch.as_tensor(o, dtype=torch.float32),
                      torch.as_tensor(g, dtype=torch.float32))
        w_hid, b_hid, w_out, b_out = self._row_weights(heads)
        z = self.actor.net.trunk(x).unsqueeze(1)  # [n, 1, width]
        z = torch.relu(torch.baddbmm(b_hid, z, w_hid))
        y = torch.baddbmm(b_out, z, w_out).squeeze(1)
        return (self.actor.max_u * torch.tanh(y)).numpy()

    def act(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray, explore: bool,
            rng: np.random.Generator) -> np.ndarray:
        """Actions for n rows; with `explore`, Gaussian noise and random actions (baselines)."""
        u = self.greedy(o, g, heads)
        if explore:
            max_u = self.spec.max_u
            u = u + self.cfg.noise_eps * max_u * rng.standard_normal(u.shape)
            u = np.clip(u, -max_u, max_u)
            random_u = rng.uniform(-max_u, max_u, u.shape)
            take = rng.random((u.shape[0], 1)) < self.cfg.random_eps
            u = np.where(take, random_u, u)
        return u.astype(np.float32)
