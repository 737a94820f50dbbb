"""The acting side of the agent: the multi-head actor with its normalizer, on the CPU.

Used by the synchronous trainer's rollouts and by the actor processes; it is loaded from the
weights the learner publishes (`load_weights`), so it never trains.

Acting runs the actor on a handful of rows per step, where the modules' per-call costs (module
dispatch, allocations, conversions: tens of microseconds per tiny op) would outweigh the
arithmetic: `greedy` evaluates the same network from float32 copies of the weights taken after
each `load_weights` (`_ActingNet`). The torch modules stay the source of truth (weights are
loaded into them; their state dicts are the wire format).
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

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


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to("cpu", torch.float32, copy=True).contiguous()


def _buffer(*shape: int) -> tuple[torch.Tensor, np.ndarray]:
    t = torch.empty(shape, dtype=torch.float32)
    return t, t.numpy()  # one memory, two views


class RowSlots(NamedTuple):
    """Where a process's rows sit in the run's full row layout (every head's rows, in head
    order): `index[i]` is row i's position among `total`. The shared trunk runs on a buffer of
    all `total` rows with this process's rows at their positions, because a matmul's result for
    one row depends on how many rows it is computed with (the kernel changes with the shape):
    so a head's actions are the same bits whichever rows share its process."""

    index: np.ndarray
    total: int

    @staticmethod
    def identity(n: int) -> RowSlots:
        return RowSlots(np.arange(n, dtype=np.int64), n)


class _Rows:
    """One row layout (the head of each row, its slot): how its heads are evaluated, and work
    buffers."""

    def __init__(self, net: _ActingNet, heads: np.ndarray, slots: RowSlots) -> None:
        n = len(heads)
        if n == 0 or heads.min() < 0 or heads.max() >= net.heads:
            raise ValueError(f"row heads {heads.tolist()} not in [0, {net.heads})")
        idx = slots.index
        if len(idx) != n or len(np.unique(idx)) != n or idx.min() < 0 or idx.max() >= slots.total:
            raise ValueError(f"row slots {idx.tolist()} are not {n} distinct positions in "
                             f"[0, {slots.total})")
        # the rows' own part of the full-layout buffers: a view when they are contiguous
        lo = int(idx[0])
        self.sel: slice | np.ndarray = (slice(lo, lo + n) if np.array_equal(
            idx, np.arange(lo, lo + n)) else idx)
        self.xt, self.x = _buffer(slots.total, net.mean.shape[0])  # pad rows stay 0
        self.trunk = [_buffer(slots.total, w.shape[1]) for w, _, _ in net.trunk]
        self.ht, self.h = _buffer(n, 1, net.hid_w.shape[2])
        self.yt, self.y = _buffer(n, 1, net.out_w.shape[2])
        full = self.trunk[-1][0] if self.trunk else self.xt  # the trunk's output, [total, w]
        if isinstance(self.sel, slice):
            z = full[self.sel]
            self.gather: tuple[torch.Tensor, torch.Tensor] | None = None
        else:  # scattered rows: gathered into a buffer of their own after the trunk
            z = torch.empty(n, full.shape[1])
            self.gather = (full, torch.as_tensor(idx))
        self.zc = z
        self.z = z.unsqueeze(1)
        starts = [0, *(i for i in range(1, n) if heads[i] != heads[i - 1]), n]
        runs = [(int(heads[a]), slice(a, b)) for a, b in pairwise(starts)]
        # A row per head (the usual layout): one batched matmul per layer over per-row weight
        # stacks, since calls are what a step pays for most (each row its own [1, in] matmul,
        # the same bits however many rows). Several rows of one head (HER-style layouts): one
        # matmul per run, so that each head's weights are read once, not per row.
        self.batched = len(runs) == n
        if self.batched:
            same = np.array_equal(heads, np.arange(net.heads))  # then the stacks need no copy
            h = torch.as_tensor(heads)
            self.hid_w = net.hid_w if same else net.hid_w[h]
            self.out_w = net.out_w if same else net.out_w[h]
            self.hid_b, self.out_b = net.hid_b[h], net.out_b[h]  # [n, 1, out]
        h2, y2 = self.ht[:, 0], self.yt[:, 0]
        self.hid_runs = [(net.hid_b[k, 0], z[s], net.hid_w[k], h2[s]) for k, s in runs]
        self.out_runs = [(net.out_b[k, 0], h2[s], net.out_w[k], y2[s]) for k, s in runs]


class _ActingNet:
    """Actor.forward_head per row after InputNorm, on float32 copies of the weights, with no
    per-step allocation: torch for the matmuls, into preallocated outputs (numpy's OpenBLAS
    would start its own threads past about 1M multiply-adds, e.g. 16 rows of 256 x 256,
    whatever torch.set_num_threads says), numpy for the element-wise steps (a fraction of
    torch's per-call cost on arrays this small).

    The same operations in the same order as the torch modules (clamp, normalize, clamp;
    x W^T + b per trunk layer; per-head hidden ReLU layer and output; max_u * tanh), so the
    actions agree with theirs to float32 rounding. np.clip is spelled minimum(maximum(.)),
    its definition, without np.clip's Python-level wrapper.
    """

    def __init__(self, actor: Actor, norm: InputNorm) -> None:
        self.mean = torch.cat([_f32(norm.o_mean), _f32(norm.g_mean)]).numpy()
        self.std = torch.cat([_f32(norm.o_std), _f32(norm.g_std)]).numpy()
        self.clip_obs, self.norm_clip = float(norm.clip_obs), float(norm.norm_clip)
        self.trunk: list[tuple[torch.Tensor, torch.Tensor, str]] = []  # (W^T, b, activation)
        for m in actor.net.trunk:
            if isinstance(m, nn.Linear):
                self.trunk.append((_f32(m.weight).t().contiguous(), _f32(m.bias), ""))
            elif isinstance(m, nn.ReLU | nn.Tanh) and self.trunk and not self.trunk[-1][2]:
                w, b, _ = self.trunk[-1]
                self.trunk[-1] = (w, b, "relu" if isinstance(m, nn.ReLU) else "tanh")
            else:
                raise TypeError(f"no acting version of trunk layer {m}")
        hid, out = actor.net.head_hidden, actor.net.head_out
        self.hid_w, self.out_w = _f32(hid.weight), _f32(out.weight)  # [K, in, out]
        self.hid_b, self.out_b = _f32(hid.bias), _f32(out.bias)  # [K, 1, out]
        self.heads = self.hid_w.shape[0]
        self.max_u = float(actor.max_u)
        self._rows: tuple[bytes, _Rows] | None = None

    def rows(self, heads: np.ndarray, slots: RowSlots | None = None) -> _Rows:
        slots = slots or RowSlots.identity(len(heads))
        key = b"".join([np.ascontiguousarray(heads, np.int64).tobytes(), b"/",
                        np.ascontiguousarray(slots.index, np.int64).tobytes(), b"/",
                        str(slots.total).encode()])
        if self._rows is None or self._rows[0] != key:
            self._rows = (key, _Rows(self, np.asarray(heads, np.int64).copy(),
                                     RowSlots(np.asarray(slots.index, np.int64).copy(),
                                              slots.total)))
        return self._rows[1]

    def __call__(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray,
                 slots: RowSlots | None = None) -> np.ndarray:
        r = self.rows(heads, slots)
        od, c, nc, sel = o.shape[-1], self.clip_obs, self.norm_clip, r.sel
        x = r.x[sel] if isinstance(sel, slice) else np.empty((len(sel), r.x.shape[1]),
                                                             np.float32)
        x[:, :od], x[:, od:] = o, g  # cast to float32 as torch.as_tensor(.., float32) does
        np.minimum(np.maximum(x, -c, out=x), c, out=x)
        np.subtract(x, self.mean, out=x)
        np.divide(x, self.std, out=x)
        np.minimum(np.maximum(x, -nc, out=x), nc, out=x)
        if not isinstance(sel, slice):
            r.x[sel] = x
        z = r.xt
        for (w, b, act), (zt, zn) in zip(self.trunk, r.trunk, strict=True):
            torch.addmm(b, z, w, out=zt)  # every slot: see RowSlots
            if act == "relu":
                np.maximum(zn, 0.0, out=zn)
            elif act == "tanh":
                np.tanh(zn, out=zn)
            z = zt
        if r.gather is not None:
            torch.index_select(r.gather[0], 0, r.gather[1], out=r.zc)
        if r.batched:
            torch.baddbmm(r.hid_b, r.z, r.hid_w, out=r.ht)  # [n, 1, in] @ [n, in, out]
        else:
            for b, zs, w, hs in r.hid_runs:
                torch.addmm(b, zs, w, out=hs)
        np.maximum(r.h, 0.0, out=r.h)
        if r.batched:
            torch.baddbmm(r.out_b, r.ht, r.out_w, out=r.yt)
        else:
            for b, hs, w, ys in r.out_runs:
                torch.addmm(b, hs, w, out=ys)
        y = r.y[:, 0]
        return np.multiply(np.tanh(y, out=y), self.max_u)  # a fresh array: the caller's


class Policy:
    """The actor and normalizer (torch modules: what weights are loaded into and sent from)
    and the copy of them `greedy` runs, retaken after `load_weights`; weights changed in place
    otherwise are not seen by `greedy` until the next `load_weights`."""

    def __init__(self, spec: EnvSpec, cfg: AgentConfig) -> None:
        self.spec, self.cfg = spec, cfg
        self.actor = make_actor(spec, cfg)
        self.norm = make_norm(spec, cfg)
        self.version = -1
        self._net: _ActingNet | None = None  # taken at the first step after loading

    def load_weights(self, actor_state: dict[str, torch.Tensor],
                     norm_state: dict[str, torch.Tensor], version: int) -> None:
        self.actor.load_state_dict(actor_state)
        self.norm.load_state_dict(norm_state)
        self.version = version
        self._net = None

    def greedy(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray,
               slots: RowSlots | None = None) -> np.ndarray:
        """Noise-free action of head heads[i] for row i: [n, act_dim] float32; `slots`: the
        rows' places in the run's full layout (default: they are all of it)."""
        net = self._net
        if net is None:
            net = self._net = _ActingNet(self.actor, self.norm)
        return net(o, g, heads, slots)

    def act(self, o: np.ndarray, g: np.ndarray, heads: np.ndarray, explore: bool,
            rngs: Sequence[np.random.Generator],
            slots: RowSlots | None = None) -> np.ndarray:
        """Actions for n rows; with `explore`, Gaussian noise and random actions (baselines),
        row i's from its own generator rngs[i] (a head's stream, whatever its neighbours):
        act_dim standard normals, act_dim uniforms, then one uniform for the random-action
        mask."""
        u = self.greedy(o, g, heads, slots)
        if not explore:
            return u
        if len(rngs) != len(u):
            raise ValueError(f"{len(rngs)} generators for {len(u)} rows")
        max_u, act = self.spec.max_u, u.shape[1]
        noisy = np.empty(u.shape, np.float64)
        random_u = np.empty(u.shape, np.float64)
        take = np.empty((len(u), 1), np.float64)
        for i, rng in enumerate(rngs):
            noisy[i] = rng.standard_normal(act)
            random_u[i] = rng.uniform(-max_u, max_u, act)
            take[i] = rng.random()
        noisy *= self.cfg.noise_eps * max_u
        noisy += u  # float64, as u + noise was
        np.minimum(np.maximum(noisy, -max_u, out=noisy), max_u, out=noisy)
        np.copyto(noisy, random_u, where=take < self.cfg.random_eps)
        return noisy.astype(np.float32)
