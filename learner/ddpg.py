"""Bootstrapped multi-head DDPG: every head updated on its own minibatch.

Pure algorithm: no bus, no files. Three optimizer steps (`agent.update`), all with the same
losses (per head k: critic (w * (Q_k - y_k)^2).mean(), actor (w * (-Q_k(pi_k) + l2 *
|pi_k / max_u|^2)).mean(), w the minibatch's priority weights):
- "sequential", the authors' loop and the reference (`_update_sequential`): one Adam per head
  for the critic and one for the actor, each over the shared trunk plus that head; head k's
  critic step, then its actor step, k = 0..K-1. The trunk takes K steps per update.
- "batched", the fast form (`_update_batched`): the same K Adam optimizers, their gradients
  from one batched forward/backward (each head's trunk gradient from its own copy of the
  trunk), all K steps applied at once. It differs from "sequential" only in that head k's
  gradient is taken before heads 0..k-1 have moved the trunk.
- "summed" (`_update_summed`): the K losses summed into one Adam step over all parameters;
  the trunk takes one step per update.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from bher.common.config.settings import AgentConfig
from bher.common.nets.device import precision_context
from bher.common.nets.networks import MultiHeadMLP, TrunkProbes
from bher.common.nets.normalizer import Normalizer
from bher.common.nets.policy import make_actor, make_critic, make_norm
from bher.common.types import Batch, EnvSpec
from bher.learner.optim import HeadAdam


class UpdateStats(NamedTuple):
    """Means over the heads, as 0-d tensors on the learner's device: reading them (`float`)
    waits for the device, so the loop reads them once per epoch, not once per update."""

    critic_loss: torch.Tensor
    actor_loss: torch.Tensor
    q_mean: torch.Tensor

    def as_floats(self) -> tuple[float, float, float]:
        return (float(self.critic_loss), float(self.actor_loss), float(self.q_mean))


class MultiHeadDDPG:
    def __init__(self, spec: EnvSpec, cfg: AgentConfig, gamma: float,
                 device: torch.device | str = "cpu") -> None:
        self.spec, self.cfg, self.gamma = spec, cfg, gamma
        self.device = torch.device(device)
        self.actor = make_actor(spec, cfg).to(self.device)
        self.critic = make_critic(spec, cfg).to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.norm = make_norm(spec, cfg).to(self.device)
        self.o_stats = Normalizer(spec.obs_dim, cfg.norm_eps, cfg.norm_clip)
        self.g_stats = Normalizer(spec.goal_dim, cfg.norm_eps, cfg.norm_clip)
        self.actor_opt: torch.optim.Adam | HeadAdam
        self.critic_opt: torch.optim.Adam | HeadAdam
        if cfg.update == "summed":
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
            self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr)
        else:
            self.actor_opt = _head_adam(self.actor.net, cfg.actor_lr)
            self.critic_opt = _head_adam(self.critic.net, cfg.critic_lr)
        self.updates = 0  # update steps (each steps all K heads)
        # Under bfloat16 the target networks' matmul weights as autocast would cast them, cast
        # once per target update instead of on every use (they move once per cycle).
        self._targets_cast: tuple[nn.Module, nn.Module] | None = None
        self._cast_targets()

    def set_normalizer(self, o_state: dict, g_state: dict) -> None:
        """Take the statistics the replay computed over the data it holds (unchanged ones are
        not copied to the device again: they change once per cycle, not per minibatch)."""
        if all(new["count"] == old.count and np.array_equal(new["sum"], old.sum)
               and np.array_equal(new["sumsq"], old.sumsq)
               for new, old in ((o_state, self.o_stats), (g_state, self.g_stats))):
            return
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
        with self._precision():  # outputs leave the float32 output layers (networks.py)
            y = self.td_target(x2, r)
            step = {"batched": self._update_batched, "sequential": self._update_sequential,
                    "summed": self._update_summed}[self.cfg.update]
            critic_loss, actor_loss, q_mean = step(x, u, y, w)
        self.updates += 1
        return UpdateStats(critic_loss, actor_loss, q_mean)

    @torch.no_grad()
    def td_target(self, x2: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """y = clip(r + gamma * Q'_k(o2, g, pi'_k(o2, g)), -1/(1-gamma), 0) per head, from the
        normalized next inputs x2 [K, B, o+g]; the targets do not move within an update. Run
        inside the update's precision context."""
        actor_t, critic_t = self._targets_cast or (self.actor_target, self.critic_target)
        q2 = critic_t(x2, actor_t(x2))
        return torch.clamp(r + self.gamma * q2, -1.0 / (1.0 - self.gamma), 0.0)

    def _precision(self) -> torch.autocast:
        return precision_context(self.device, self.cfg.precision)

    def _actor_loss(self, pi: torch.Tensor, q_pi: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Per-head actor losses [..., B] -> [...]: maximize Q with an L2 action penalty, both
        weighted by priority (as the authors weight them)."""
        l2 = (pi / self.spec.max_u).pow(2).mean(dim=-1)
        return (w * (self.cfg.action_l2 * l2 - q_pi)).mean(dim=-1)

    def _update_batched(self, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor,
                        w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        critic_opt, actor_opt = self.critic_opt, self.actor_opt
        assert isinstance(critic_opt, HeadAdam) and isinstance(actor_opt, HeadAdam)
        # Critic: each head's own trunk gradient (probes), all from one backward.
        trunk = self.critic.net.trunk_probes()
        q = self.critic(x, u, trunk)
        critic_loss = (w * (q - y).pow(2)).mean(dim=1)  # [K]
        critic_opt.step_all(*_grads(critic_loss.sum(), trunk, critic_opt.heads))
        _stepped()
        # Actor: through the updated critic (critic step before actor step, as the reference).
        trunk = self.actor.net.trunk_probes()
        pi = self.actor(x, trunk)
        actor_loss = self._actor_loss(pi, self.critic(x, pi), w)
        actor_opt.step_all(*_grads(actor_loss.sum(), trunk, actor_opt.heads))
        return critic_loss.detach().mean(), actor_loss.detach().mean(), q.detach().mean()

    def _update_sequential(self, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor,
                           w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        critic_opt, actor_opt = self.critic_opt, self.actor_opt
        assert isinstance(critic_opt, HeadAdam) and isinstance(actor_opt, HeadAdam)
        critic_opt.begin_update()
        actor_opt.begin_update()
        c_losses, a_losses, q_means = [], [], []
        for k in range(x.shape[0]):
            q = self.critic.forward_head(x[k], u[k], k)
            loss = (w[k] * (q - y[k]).pow(2)).mean()
            grads = torch.autograd.grad(loss, critic_opt.trunk + critic_opt.heads)
            critic_opt.step_head(k, list(grads[:len(critic_opt.trunk)]),
                                 list(grads[len(critic_opt.trunk):]))
            _stepped()
            pi = self.actor.forward_head(x[k], k)
            a_loss = self._actor_loss(pi, self.critic.forward_head(x[k], pi, k), w[k])
            grads = torch.autograd.grad(a_loss, actor_opt.trunk + actor_opt.heads)
            actor_opt.step_head(k, list(grads[:len(actor_opt.trunk)]),
                                list(grads[len(actor_opt.trunk):]))
            _stepped()
            c_losses.append(loss.detach())
            a_losses.append(a_loss.detach())
            q_means.append(q.detach().mean())
        return (torch.stack(c_losses).mean(), torch.stack(a_losses).mean(),
                torch.stack(q_means).mean())

    def _update_summed(self, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor,
                       w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = self.critic(x, u)
        critic_loss = (w * (q - y).pow(2)).mean(dim=1)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.sum().backward()
        self.critic_opt.step()
        _stepped()
        pi = self.actor(x)
        actor_loss = self._actor_loss(pi, self.critic(x, pi), w)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.sum().backward()
        self.actor_opt.step()
        return critic_loss.detach().mean(), actor_loss.detach().mean(), q.detach().mean()

    @torch.no_grad()
    def _cast_targets(self) -> None:
        """Refresh the bfloat16 copies of the target networks (bfloat16 precision only): every
        weight autocast would cast, i.e. all but the float32 output layers'."""
        if self.cfg.precision != "bfloat16":
            return
        if self._targets_cast is None:
            pair = (copy.deepcopy(self.actor_target), copy.deepcopy(self.critic_target))
            for net in pair:
                for name, p in net.named_parameters():
                    if ".head_out." not in name:
                        p.data = p.data.to(torch.bfloat16)
            self._targets_cast = pair
        for net, target in zip(self._targets_cast, (self.actor_target, self.critic_target),
                               strict=True):
            for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                p.copy_(tp)

    @torch.no_grad()
    def update_targets(self) -> None:
        tau = self.cfg.polyak
        # The authors' K per-head target updates each include the shared trunk.
        tau_trunk = tau ** self.cfg.heads if self.cfg.target_trunk_per_head else tau
        for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            for (name, p), tp in zip(net.named_parameters(), target.parameters(), strict=True):
                t = tau_trunk if ".trunk." in name else tau
                tp.mul_(t).add_(p, alpha=1.0 - t)
        self._cast_targets()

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
            # tensors, not numpy arrays, so that checkpoints load with weights_only=True
            "o_stats": _tensors(self.o_stats.state_dict()),
            "g_stats": _tensors(self.g_stats.state_dict()),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self._cast_targets()
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.o_stats.load_state_dict(_arrays(state["o_stats"]))
        self.g_stats.load_state_dict(_arrays(state["g_stats"]))
        self._push_norm()
        self.updates = int(state["updates"])


def _stepped() -> None:
    """After an optimizer step inside the update's autocast: autocast keeps its bfloat16 cast
    of each parameter until the context ends, and would go on computing with the weights from
    before the step (the actor would learn through the critic before its step)."""
    torch.clear_autocast_cache()  # nothing to clear in float32


def _tensors(state: dict) -> dict:
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in state.items()}


def _arrays(state: dict) -> dict:
    return {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in state.items()}


def _head_adam(net: MultiHeadMLP, lr: float) -> HeadAdam:
    return HeadAdam(net.trunk_parameters(), net.head_parameters(), net.heads, lr)


def _grads(loss: torch.Tensor, trunk: TrunkProbes,
           heads: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per-head trunk gradients ([K, out, in], [K, out] per layer) and the stacked heads'
    gradients, from one backward of the summed per-head losses."""
    probes = [t for pair in trunk for t in pair]
    grads = torch.autograd.grad(loss, probes + heads)
    return list(grads[:len(probes)]), list(grads[len(probes):])
