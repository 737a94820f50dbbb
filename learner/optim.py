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
p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps); `step_all` runs torch's fused
Adam itself, `step_head` the same formula on one head's slice of its state.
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
        # Row k of delta i is head k's Adam step for trunk parameter i: one fused torch Adam over
        # these [K, *S] stand-ins and the stacked heads runs all K optimizers in one kernel.
        self._delta = [torch.zeros((k, *p.shape), dtype=p.dtype, device=p.device,
                                   requires_grad=True) for p in trunk]
        self._opt = torch.optim.Adam(self._delta + heads, lr=lr, betas=betas, eps=eps,
                                     fused=True)

    def _state(self) -> list[dict[str, torch.Tensor]]:
        """Moments and step count of every stand-in and head (torch.optim.Adam's layout)."""
        out = []
        for p in self._delta + self.heads:
            st = self._opt.state[p]
            if not st:
                st["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            out.append(st)
        return out

    @torch.no_grad()
    def step_all(self, trunk_grads: list[torch.Tensor], head_grads: list[torch.Tensor]) -> None:
        """Every head's optimizer steps once. trunk_grads[i] is [K, *S] (row k: head k's own
        gradient), head_grads[i] has its parameter's stacked shape."""
        for d, g in zip(self._delta, trunk_grads, strict=True):
            d.zero_()
            d.grad = g.contiguous()
        for p, g in zip(self.heads, head_grads, strict=True):
            p.grad = g.contiguous()
        self._opt.step()
        for p, d in zip(self.trunk, self._delta, strict=True):
            p.add_(d.sum(dim=0))
        for t in self._delta + self.heads:
            t.grad = None

    def begin_update(self) -> None:
        """Before the K `step_head` calls of one update: every optimizer's step count moves."""
        for st in self._state():
            st["step"] += 1

    @torch.no_grad()
    def step_head(self, k: int, trunk_grads: list[torch.Tensor],
                  head_grads: list[torch.Tensor]) -> None:
        """Head k's optimizer steps: trunk_grads[i] has the trunk parameter's shape, head_grads[i]
        the stacked shape (only slice k is read)."""
        b1, b2 = self.betas
        states = self._state()
        t = float(states[0]["step"].item())
        step, bc2 = self.lr / (1.0 - b1 ** t), math.sqrt(1.0 - b2 ** t)
        n = len(self.trunk)
        pairs = [(p, st, g) for p, st, g in zip(self.trunk, states[:n], trunk_grads, strict=True)]
        pairs += [(p[k], st, g[k]) for p, st, g in
                  zip(self.heads, states[n:], head_grads, strict=True)]
        for p, st, g in pairs:
            m, v = st["exp_avg"][k], st["exp_avg_sq"][k]
            m.mul_(b1).add_(g, alpha=1.0 - b1)
            v.mul_(b2).addcmul_(g, g, value=1.0 - b2)
            p.addcdiv_(m, v.sqrt() / bc2 + self.eps, value=-step)

    def state_dict(self) -> dict[str, object]:
        return self._opt.state_dict()

    def load_state_dict(self, state: dict[str, object]) -> None:
        self._opt.load_state_dict(state)
