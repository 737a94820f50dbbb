"""K Adam optimizers, one per head, over the shared trunk plus that head (the authors' setup).

Head k's optimizer owns the trunk parameters and slice k of every stacked head parameter. The
K optimizers' states live in one place: for each trunk parameter of shape S a first and
second moment of shape [K, *S] (row k is head k's), for each stacked head parameter [K, ...]
moments of the same shape (slice k is head k's). All K optimizers take one step per update,
so they share one step count.

Two ways to step them, with the same state:
- `step_head(k, ...)`: head k's optimizer alone, with gradients taken after heads 0..k-1 have
  stepped (the authors' sequential loop, the reference).
- `step_all(...)`: all K at once from per-head gradients taken at the same parameters (one
  batched backward); the trunk moves by the sum of the K Adam steps.
They agree exactly for K = 1 and for gradients that do not change between heads.

The arithmetic is torch.optim.Adam's (L2-free, amsgrad off):
p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
"""

from __future__ import annotations

import math

import torch


class HeadAdam:
    def __init__(self, trunk: list[torch.Tensor], heads: list[torch.Tensor], k: int, lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        for p in heads:
            if p.shape[0] != k:
                raise ValueError(f"head parameter of shape {tuple(p.shape)} is not stacked by {k}")
        self.trunk, self.heads, self.k = trunk, heads, k
        self.lr, self.betas, self.eps = lr, betas, eps
        self.t = 0
        self.trunk_m = [torch.zeros((k, *p.shape), dtype=p.dtype, device=p.device) for p in trunk]
        self.trunk_v = [torch.zeros_like(m) for m in self.trunk_m]
        self.head_m = [torch.zeros_like(p) for p in heads]
        self.head_v = [torch.zeros_like(p) for p in heads]

    def _factors(self) -> tuple[float, float]:
        b1, b2 = self.betas
        return self.lr / (1.0 - b1 ** self.t), math.sqrt(1.0 - b2 ** self.t)

    @staticmethod
    def _moments(m: torch.Tensor, v: torch.Tensor, g: torch.Tensor, b1: float,
                 b2: float) -> None:
        m.mul_(b1).add_(g, alpha=1.0 - b1)
        v.mul_(b2).addcmul_(g, g, value=1.0 - b2)

    @torch.no_grad()
    def step_all(self, trunk_grads: list[torch.Tensor], head_grads: list[torch.Tensor]) -> None:
        """Every head's optimizer steps once. trunk_grads[i] is [K, *S] (row k: head k's own
        gradient), head_grads[i] has its parameter's stacked shape."""
        self.t += 1
        b1, b2 = self.betas
        step, bc2 = self._factors()
        for p, m, v, g in zip(self.trunk, self.trunk_m, self.trunk_v, trunk_grads, strict=True):
            self._moments(m, v, g, b1, b2)
            p.sub_((m / (v.sqrt() / bc2 + self.eps)).sum(dim=0), alpha=step)
        for p, m, v, g in zip(self.heads, self.head_m, self.head_v, head_grads, strict=True):
            self._moments(m, v, g, b1, b2)
            p.addcdiv_(m, v.sqrt() / bc2 + self.eps, value=-step)

    def begin_update(self) -> None:
        """Before the K `step_head` calls of one update: every optimizer's step count moves."""
        self.t += 1

    @torch.no_grad()
    def step_head(self, k: int, trunk_grads: list[torch.Tensor],
                  head_grads: list[torch.Tensor]) -> None:
        """Head k's optimizer steps: trunk_grads[i] has the trunk parameter's shape, head_grads[i]
        the stacked shape (only slice k is read)."""
        b1, b2 = self.betas
        step, bc2 = self._factors()
        for p, m, v, g in zip(self.trunk, self.trunk_m, self.trunk_v, trunk_grads, strict=True):
            self._moments(m[k], v[k], g, b1, b2)
            p.addcdiv_(m[k], v[k].sqrt() / bc2 + self.eps, value=-step)
        for p, m, v, g in zip(self.heads, self.head_m, self.head_v, head_grads, strict=True):
            self._moments(m[k], v[k], g[k], b1, b2)
            p[k].addcdiv_(m[k], v[k].sqrt() / bc2 + self.eps, value=-step)

    def state_dict(self) -> dict[str, object]:
        return {"t": self.t, "trunk_m": [m.clone() for m in self.trunk_m],
                "trunk_v": [v.clone() for v in self.trunk_v],
                "head_m": [m.clone() for m in self.head_m],
                "head_v": [v.clone() for v in self.head_v]}

    def load_state_dict(self, state: dict[str, object]) -> None:
        for name in ("trunk_m", "trunk_v", "head_m", "head_v"):
            mine: list[torch.Tensor] = getattr(self, name)
            theirs = state[name]
            if not isinstance(theirs, list) or len(theirs) != len(mine) or any(
                    tuple(a.shape) != tuple(b.shape) for a, b in zip(mine, theirs, strict=True)):
                raise ValueError(f"optimizer state {name} does not match the network")
            for a, b in zip(mine, theirs, strict=True):
                a.copy_(b)
        self.t = int(state["t"])  # type: ignore[call-overload]
