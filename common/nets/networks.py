"""Bootstrapped networks: a trunk shared by all heads and K heads computed batched.

Heads hold their weights stacked as [K, in, out] so that all heads run in one `baddbmm`: a
`[K, B, in]` input (each head its own minibatch) gives a `[K, B, out]` output. Inputs arrive
normalized (`InputNorm` runs first, in the agent and in the policy).

Two trunk styles (`agent.trunk`): "authors" is the BHER authors' network, whose last shared
layer has no ReLU (the critic's trunk ends linear, the actor's in a tanh); "relu" puts a ReLU
after every trunk layer. Weights start Xavier-uniform with zero biases (the authors', TF's
`xavier_initializer`) or with torch's nn.Linear default (`agent.init = "torch"`).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch import nn

TrunkProbes = list[tuple[torch.Tensor, torch.Tensor]]
"""Per trunk Linear layer, (weight [K, out, in], bias [K, out]) stand-ins whose gradients are
each head's own gradient of that layer (`MultiHeadMLP.trunk_probes`)."""


class _PerHeadLinear(torch.autograd.Function):
    """A shared Linear on [K, B, in] (one matmul) whose weight gradient is kept per head: the
    backward hands head k's gradient, x_k^T dy_k, to the probes instead of summing over k."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor,
                probe_w: torch.Tensor, probe_b: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        k, b, n = x.shape
        return torch.addmm(bias, x.reshape(k * b, n), weight.t()).reshape(k, b, -1)

    @staticmethod
    def backward(ctx: Any, gy: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        k, b, n = x.shape
        gx = gw = gb = None
        # Under autocast (agent.precision bfloat16) gy arrives in bfloat16: the backward's
        # matmuls run in it too, and each gradient leaves in its input's dtype.
        if ctx.needs_input_grad[0]:
            gx = (gy.reshape(k * b, -1) @ weight.to(gy.dtype)).reshape(k, b, n).to(x.dtype)
        if ctx.needs_input_grad[3]:
            gw = torch.bmm(gy.transpose(1, 2), x.to(gy.dtype)).to(weight.dtype)
        if ctx.needs_input_grad[4]:  # summed in gy's dtype (accumulated in float, rounded to
            # bfloat16 under autocast, as gw is), then cast: half the time of sum(dtype=) here
            gb = gy.sum(dim=1).to(weight.dtype)
        return gx, None, None, gw, gb


class _BFloat16Tanh(torch.autograd.Function):
    """tanh of a bfloat16 tensor computed in float32 (torch's bfloat16 tanh runs ~2x slower
    here than the casts and a float32 tanh together); the same bfloat16 result. The backward
    stays in bfloat16, where torch's tanh_backward is fast."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = x.float().tanh_().to(x.dtype)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, gy: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(gy.to(y.dtype), y)


class _BFloat16ReLU(torch.autograd.Function):
    """ReLU of a bfloat16 tensor through its int16 bits (`_relu_`; unlike torch.relu, a NaN
    with the sign bit set becomes 0); torch's backward."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = x.view(torch.int16).clamp_min(0).view(torch.bfloat16)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, gy: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.threshold_backward(gy.to(y.dtype), y, 0)


def relu(x: torch.Tensor) -> torch.Tensor:
    """torch.relu; bfloat16 through `_BFloat16ReLU` (torch's bfloat16 one is ~3x slower)."""
    return _BFloat16ReLU.apply(x) if x.dtype == torch.bfloat16 else torch.relu(x)


class _ReLU(nn.ReLU):
    """nn.ReLU (the policy's fast path reads it as one), computed by `relu`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return relu(x)


class _Tanh(nn.Tanh):
    """nn.Tanh (the policy's fast path reads it as one), bfloat16 through `_BFloat16Tanh`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return _BFloat16Tanh.apply(x) if x.dtype == torch.bfloat16 else torch.tanh(x)


def _float32_output(layer: Any, h: torch.Tensor) -> torch.Tensor:
    """The output layer, in float32 also under autocast (agent.precision bfloat16): bfloat16
    keeps 3 significant digits, so Q ~ -20 would round by 0.06, as much as the heads differ.
    The output layer is a sliver of the FLOPs."""
    if torch.is_autocast_enabled(h.device.type):
        with torch.autocast(h.device.type, enabled=False):
            return layer(h.float())
    return layer(h)


class StackedLinear(nn.Module):
    """K independent linear layers applied at once: [K, B, in] -> [K, B, out]."""

    def __init__(self, heads: int, n_in: int, n_out: int, init: str = "xavier") -> None:
        super().__init__()
        if init == "xavier":
            bound = math.sqrt(6.0 / (n_in + n_out))
            self.weight = nn.Parameter(torch.empty(heads, n_in, n_out).uniform_(-bound, bound))
            self.bias = nn.Parameter(torch.zeros(heads, 1, n_out))
        else:
            bound = 1.0 / math.sqrt(n_in)  # same init as nn.Linear
            self.weight = nn.Parameter(torch.empty(heads, n_in, n_out).uniform_(-bound, bound))
            self.bias = nn.Parameter(torch.empty(heads, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def _linear(n_in: int, n_out: int, init: str) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    if init == "xavier":
        nn.init.xavier_uniform_(layer.weight)
        nn.init.zeros_(layer.bias)
    return layer


class MultiHeadMLP(nn.Module):
    """Trunk of `shared_layers` layers, then per head one ReLU layer and a linear output.

    `last_activation` ends the trunk: "relu", "tanh" or "none" (the authors' critic)."""

    def __init__(self, n_in: int, n_out: int, heads: int, hidden: int, shared_layers: int,
                 last_activation: str = "relu", init: str = "xavier") -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = n_in
        for i in range(shared_layers):
            layers.append(_linear(width, hidden, init))
            act = "relu" if i < shared_layers - 1 else last_activation
            if act == "relu":
                layers.append(_ReLU())
            elif act == "tanh":
                layers.append(_Tanh())
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.head_hidden = StackedLinear(heads, width, hidden, init)
        self.head_out = StackedLinear(heads, hidden, n_out, init)
        self.heads = heads

    def trunk_linears(self) -> list[nn.Linear]:
        return [m for m in self.trunk if isinstance(m, nn.Linear)]

    def trunk_parameters(self) -> list[nn.Parameter]:
        """Weight and bias of each trunk Linear, in the order `trunk_probes` lays them out."""
        return [p for lin in self.trunk_linears() for p in (lin.weight, lin.bias)]

    def head_parameters(self) -> list[nn.Parameter]:
        """The stacked head parameters, each [K, ...] (slice k belongs to head k alone)."""
        return [self.head_hidden.weight, self.head_hidden.bias, self.head_out.weight,
                self.head_out.bias]

    def trunk_probes(self) -> TrunkProbes:
        """Stand-ins for the trunk's parameters, one row per head: `forward(x, trunk=probes)`
        then `torch.autograd.grad(loss, probes)` gives every head's own trunk gradient from one
        backward (their values are never read; they are zero-stride views)."""
        out = []
        for lin in self.trunk_linears():
            zero = torch.zeros((), dtype=lin.weight.dtype, device=lin.weight.device,
                               requires_grad=True)
            out.append((zero.expand(self.heads, *lin.weight.shape),
                        zero.expand(self.heads, *lin.bias.shape)))
        return out

    def _heads(self, z: torch.Tensor) -> torch.Tensor:
        return _float32_output(self.head_out, relu(self.head_hidden(z)))

    def forward(self, x: torch.Tensor, trunk: TrunkProbes | None = None) -> torch.Tensor:
        """x [K, B, in]: head k sees x[k]. Returns [K, B, out]. With `trunk` (from
        `trunk_probes`), the trunk's weight gradients go per head to the probes."""
        k, b, _ = x.shape
        if trunk is None:
            z = self.trunk(x.reshape(k * b, -1)).reshape(k, b, -1)
        else:
            z, probes = x, iter(trunk)
            for m in self.trunk:
                if isinstance(m, nn.Linear):
                    pw, pb = next(probes)
                    z = _PerHeadLinear.apply(z, m.weight, m.bias, pw, pb)
                else:
                    z = m(z)
        return self._heads(z)

    def forward_head(self, x: torch.Tensor, head: int) -> torch.Tensor:
        """Head `head` alone on x [B, in] (the authors' per-head graph). Returns [B, out]."""
        z = self.trunk(x)
        hid, out = self.head_hidden, self.head_out
        z = relu(torch.addmm(hid.bias[head], z, hid.weight[head]))
        return _float32_output(lambda h: torch.addmm(out.bias[head], h, out.weight[head]), z)

    def all_heads_weights(self, dtype: torch.dtype) -> AllHeadsWeights:
        """The weights `forward_all` multiplies by, cast once to the compute `dtype` (the output
        layer stays float32, as in `_float32_output`): cast per call, not per chunk."""
        hid, out = self.head_hidden, self.head_out
        k, width, hidden = hid.weight.shape
        trunk: list[tuple[torch.Tensor | None, torch.Tensor | None, str]] = []
        for m in self.trunk:
            if isinstance(m, nn.Linear):
                trunk.append((m.weight.detach().to(dtype).t(), m.bias.detach().to(dtype), ""))
            elif isinstance(m, nn.ReLU | nn.Tanh):
                trunk.append((None, None, "relu" if isinstance(m, nn.ReLU) else "tanh"))
            else:
                raise TypeError(f"forward_all knows no trunk module {type(m).__name__}")
        w_all = hid.weight.detach().permute(1, 0, 2).reshape(width, k * hidden).to(dtype)
        out_w = out.weight.detach().float()
        return AllHeadsWeights(trunk, w_all, hid.bias.detach().reshape(k * hidden).to(dtype),
                               out_w, out.bias.detach().float(), list(out_w[:, :, 0]))

    @torch.no_grad()
    def forward_all(self, x: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
        """x [B, in]: every head sees the same batch (trunk computed once). Returns [K, B, out].

        For scoring many transitions (Algorithm 1 scores batch x updates x K per cycle: 81 920
        for the robotics preset), without autograd, `chunk` rows at a time
        (`forward_all_chunk`). Under autocast (agent.precision bfloat16) the matmuls run in
        its dtype, as autocast would run them, and the output layer in float32."""
        w = self.all_heads_weights(compute_dtype(x.device))
        k, hidden, n_out = w.out_w.shape
        q = x.new_empty(k, x.shape[0], n_out, dtype=torch.float32)
        scratch = w.scratch(min(chunk, x.shape[0]))
        for start in range(0, x.shape[0], chunk):
            rows = x[start:start + chunk]
            self.forward_all_chunk(rows, w, q[:, start:start + rows.shape[0]], scratch)
        return q

    @torch.no_grad()
    def forward_all_chunk(self, x: torch.Tensor, w: AllHeadsWeights, out: torch.Tensor,
                          scratch: torch.Tensor | None) -> None:
        """`forward_all` of some rows x [rows, in] into out [K, rows, out]. The K hidden
        layers are one [width, K * hidden] matmul and activations are computed in place. The
        caller reuses `scratch` (`AllHeadsWeights.scratch`) and `out` from chunk to chunk:
        on this machine a pass over freshly allocated memory costs several times one over
        memory already in use, and a pass over all 81 920 rows more than the matmul before
        it. 1 024 rows a chunk is the fastest size (bench/bench_score.py)."""
        k, hidden, n_out = w.out_w.shape
        with torch.autocast(x.device.type, enabled=False):
            z = x.to(w.hidden_w.dtype)
            for weight, bias, act in w.trunk:
                if weight is not None:
                    z = torch.addmm(bias, z, weight)
                elif act == "relu":
                    _relu_(z)
                else:
                    z.tanh_()
            h = _relu_(torch.addmm(w.hidden_b, z, w.hidden_w))
            if scratch is not None:  # the output layer runs in float32 (`_float32_output`)
                h = scratch[:h.shape[0]].copy_(h)
            if n_out == 1:  # K matrix-vector products: the fastest form of it here
                for j, col in enumerate(w.out_cols):
                    torch.mv(h[:, j * hidden:(j + 1) * hidden], col, out=out[j, :, 0])
            else:
                out.copy_(torch.bmm(h.view(-1, k, hidden).transpose(0, 1), w.out_w))
            out.add_(w.out_b)


class AllHeadsWeights(NamedTuple):
    """`MultiHeadMLP.forward_all`'s weights: per trunk module (weight^T, bias, "") for a
    Linear or (None, None, activation); the K hidden layers side by side; the output layer."""

    trunk: list[tuple[torch.Tensor | None, torch.Tensor | None, str]]
    hidden_w: torch.Tensor  # [width, K * hidden]
    hidden_b: torch.Tensor  # [K * hidden]
    out_w: torch.Tensor  # [K, hidden, n_out], float32
    out_b: torch.Tensor  # [K, 1, n_out], float32
    out_cols: list[torch.Tensor]  # out_w[k, :, 0] per head (read where n_out is 1)

    def scratch(self, rows: int) -> torch.Tensor | None:
        """The float32 buffer for the hidden activations of `rows` rows (None in float32)."""
        if self.hidden_w.dtype == torch.float32:
            return None
        return self.hidden_w.new_empty(rows, self.hidden_w.shape[1], dtype=torch.float32)


def compute_dtype(device: torch.device) -> torch.dtype:
    """The matmuls' dtype here: autocast's where it is on, else float32."""
    on = torch.is_autocast_enabled(device.type)
    return torch.get_autocast_dtype(device.type) if on else torch.float32


def _relu_(x: torch.Tensor) -> torch.Tensor:
    """ReLU in place. A bfloat16 goes through its int16 bits: it is negative exactly when they
    are, and torch's int16 clamp runs ~6x faster here than its bfloat16 one (a NaN with
    the sign bit set becomes 0)."""
    (x.view(torch.int16) if x.dtype == torch.bfloat16 else x).clamp_min_(0)
    return x


class InputNorm(nn.Module):
    """Clip, then normalize (o, g) with running statistics held as buffers."""

    def __init__(self, obs_dim: int, goal_dim: int, clip_obs: float, norm_clip: float) -> None:
        super().__init__()
        self.register_buffer("o_mean", torch.zeros(obs_dim))
        self.register_buffer("o_std", torch.ones(obs_dim))
        self.register_buffer("g_mean", torch.zeros(goal_dim))
        self.register_buffer("g_std", torch.ones(goal_dim))
        self.clip_obs = clip_obs
        self.norm_clip = norm_clip

    def forward(self, o: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        o = torch.clamp(o, -self.clip_obs, self.clip_obs)
        g = torch.clamp(g, -self.clip_obs, self.clip_obs)
        o = torch.clamp((o - self.o_mean) / self.o_std, -self.norm_clip, self.norm_clip)
        g = torch.clamp((g - self.g_mean) / self.g_std, -self.norm_clip, self.norm_clip)
        return torch.cat([o, g], dim=-1)

    def set_stats(self, o_stats: tuple[torch.Tensor, torch.Tensor],
                  g_stats: tuple[torch.Tensor, torch.Tensor]) -> None:
        self.o_mean.copy_(o_stats[0])
        self.o_std.copy_(o_stats[1])
        self.g_mean.copy_(g_stats[0])
        self.g_std.copy_(g_stats[1])


class Actor(nn.Module):
    """pi_k(o, g) = max_u * tanh(head_k(trunk(norm(o, g))))."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, max_u: float, heads: int,
                 hidden: int, shared_layers: int, trunk: str = "authors",
                 init: str = "xavier") -> None:
        super().__init__()
        last = "tanh" if trunk == "authors" else "relu"
        self.net = MultiHeadMLP(obs_dim + goal_dim, act_dim, heads, hidden, shared_layers,
                                last, init)
        self.max_u = max_u

    def forward(self, x: torch.Tensor, trunk: TrunkProbes | None = None) -> torch.Tensor:
        """x [K, B, o+g] normalized inputs; head k acts on x[k]."""
        return self.max_u * torch.tanh(self.net(x, trunk))

    def forward_head(self, x: torch.Tensor, head: int) -> torch.Tensor:
        return self.max_u * torch.tanh(self.net.forward_head(x, head))


class Critic(nn.Module):
    """Q_k(o, g, u) = head_k(trunk([norm(o, g), u / max_u]))."""

    def __init__(self, obs_dim: int, goal_dim: int, act_dim: int, max_u: float, heads: int,
                 hidden: int, shared_layers: int, trunk: str = "authors",
                 init: str = "xavier") -> None:
        super().__init__()
        last = "none" if trunk == "authors" else "relu"
        self.net = MultiHeadMLP(obs_dim + goal_dim + act_dim, 1, heads, hidden, shared_layers,
                                last, init)
        self.max_u = max_u

    def forward(self, x: torch.Tensor, u: torch.Tensor,
                trunk: TrunkProbes | None = None) -> torch.Tensor:
        """x [K, B, o+g], u [K, B, act] -> Q [K, B]."""
        return self.net(torch.cat([x, u / self.max_u], dim=-1), trunk).squeeze(-1)

    def forward_head(self, x: torch.Tensor, u: torch.Tensor, head: int) -> torch.Tensor:
        """Head `head` alone: x [B, o+g], u [B, act] -> Q [B]."""
        return self.net.forward_head(torch.cat([x, u / self.max_u], dim=-1), head).squeeze(-1)


def q_variance(critic: Critic, norm: InputNorm, o: torch.Tensor, g: torch.Tensor,
               u: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """Population variance of Q(o, g, u) across the K critic heads, per transition [B]. The
    inputs' normalization too goes `chunk` rows at a time (`forward_all_chunk`), and only
    the variances are kept."""
    with torch.no_grad():
        w = critic.net.all_heads_weights(compute_dtype(o.device))
        n, k = o.shape[0], w.out_w.shape[0]
        out = o.new_empty(n, dtype=torch.float32)
        q = o.new_empty(k, min(chunk, n), 1, dtype=torch.float32)
        scratch = w.scratch(min(chunk, n))
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            x = torch.cat([norm(o[s:e], g[s:e]), u[s:e] / critic.max_u], dim=-1)
            qs = q[:, :e - s, 0]
            critic.net.forward_all_chunk(x, w, q[:, :e - s], scratch)
            # the variance across heads by hand: torch.var over the short, strided axis is
            # slower here than these four passes
            qs = qs - qs.mean(dim=0)
            torch.mean(qs.square_(), dim=0, out=out[s:e])
        return out
