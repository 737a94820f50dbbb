"""Bootstrapped multi-head DDPG: every head updated on its own minibatch in one batched step.

Pure algorithm: no bus, no files. The update reads top to bottom in `update`.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import torch

from bher.common.config import AgentConfig
from bher.common.networks import Critic
from bher.common.normalizer import Normalizer
from bher.common.policy import make_actor, make_norm
from bher.common.types import Batch, EnvSpec


class UpdateStats(NamedTuple):
    critic_loss: float
    actor_loss: float
    q_mean: float


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device cuda requested but torch sees no CUDA device")
    return torch.device(name)


class MultiHeadDDPG:
    def __init__(self, spec: EnvSpec, cfg: AgentConfig, gamma: float,
                 device: torch.device | str = "cpu") -> None:
        self.spec, self.cfg, self.gamma = spec, cfg, gamma
        self.device = torch.device(device)
        self.actor = make_actor(spec, cfg).to(self.device)
        self.critic = Critic(spec.obs_dim, spec.goal_dim, spec.act_dim, spec.max_u, cfg.heads,
                             cfg.hidden, cfg.shared_layers).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.norm = make_norm(spec, cfg).to(self.device)
        self.o_stats = Normalizer(spec.obs_dim, cfg.norm_eps, cfg.norm_clip)
        self.g_stats = Normalizer(spec.goal_dim, cfg.norm_eps, cfg.norm_clip)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        self.updates = 0  # batched update steps (each steps all K heads)

    def set_normalizer(self, o_state: dict, g_state: dict) -> None:
        """Take the statistics the replay computed over the data it holds."""
        self.o_stats.load_state_dict(o_state)
        self.g_stats.load_state_dict(g_state)
        self._push_norm()

    def _push_norm(self) -> None:
        self.norm.set_stats(self.o_stats.torch_stats(self.device),
                            self.g_stats.torch_stats(self.device))

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        if not x.flags.writeable:  # decoded off the wire (np.frombuffer): torch wants a copy
            x = np.array(x)
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    def update(self, batch: Batch) -> UpdateStats:
        """One step of every head on its own minibatch: transitions [K, B, ...]."""
        tr = batch.transitions
        o, g, u, r, o2 = (self._tensor(a) for a in (tr.o, tr.g, tr.u, tr.r, tr.o2))
        w = self._tensor(batch.weights)
        x, x2 = self.norm(o, g), self.norm(o2, g)

        # Critic: y = clip(r + gamma * Q'_k(o2, g, pi'_k(o2, g)), -1/(1-gamma), 0), per head.
        with torch.no_grad():
            q2 = self.critic_target(x2, self.actor_target(x2))
            y = torch.clamp(r + self.gamma * q2, -1.0 / (1.0 - self.gamma), 0.0)
        q = self.critic(x, u)
        # Sum over heads, mean over each head's batch: each head's gradient is its own loss's.
        critic_loss = (w * (q - y).pow(2)).mean(dim=1).sum()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # Actor: maximize Q_k(o, g, pi_k(o, g)) with an L2 penalty on the actions.
        pi = self.actor(x)
        q_pi = self.critic(x, pi)
        l2 = (pi / self.spec.max_u).pow(2).mean(dim=(1, 2))
        actor_loss = (-(w * q_pi).mean(dim=1) + self.cfg.action_l2 * l2).sum()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        self.updates += 1
        k = q.shape[0]
        return UpdateStats(critic_loss.item() / k, actor_loss.item() / k, q.mean().item())

    @torch.no_grad()
    def update_targets(self) -> None:
        tau = self.cfg.polyak
        for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                tp.mul_(tau).add_(p, alpha=1.0 - tau)

    def actor_state(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.actor.state_dict().items()}

    def critic_state(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.critic.state_dict().items()}

    def norm_state(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.norm.state_dict().items()}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "o_stats": self.o_stats.state_dict(), "g_stats": self.g_stats.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.o_stats.load_state_dict(state["o_stats"])
        self.g_stats.load_state_dict(state["g_stats"])
        self._push_norm()
        self.updates = int(state["updates"])
