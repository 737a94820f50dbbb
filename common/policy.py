"""The acting side of the agent: the multi-head actor with its normalizer, on the CPU.

Used by the synchronous trainer's rollouts and by the actor processes; it is loaded from the
weights the learner publishes (`load_weights`), so it never trains.
"""

from __future__ import annotations

import numpy as np
import torch

from bher.common.config import AgentConfig
from bher.common.networks import Actor, Critic, InputNorm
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

    def load_weights(self, actor_state: dict[str, torch.Tensor],
                     norm_state: dict[str, torch.Tensor], version: int) -> None:
        self.actor.load_state_dict(actor_state)
        self.norm.load_state_dict(norm_state)
        self.version = version

    @torch.no_grad()
    def greedy(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray) -> np.ndarray:
        """Noise-free action of head heads[i] for row i: [n, act_dim]."""
        x = self.norm(torch.as_tensor(o, dtype=torch.float32),
                      torch.as_tensor(g, dtype=torch.float32))
        net = self.actor.net
        h = torch.as_tensor(heads, dtype=torch.long)
        z = net.trunk(x).unsqueeze(1)  # [n, 1, width]
        hid, out = net.head_hidden, net.head_out
        z = torch.relu(torch.baddbmm(hid.bias[h], z, hid.weight[h]))
        y = torch.baddbmm(out.bias[h], z, out.weight[h]).squeeze(1)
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
