"""Batched heads against K separate networks; the normalizer against numpy; the policy."""

import numpy as np
import pytest
import torch
from torch import nn

from bher.common.config.settings import AgentConfig
from bher.common.nets.networks import InputNorm, MultiHeadMLP, q_variance
from bher.common.nets.normalizer import Normalizer
from bher.common.nets.policy import Policy
from bher.common.types import EnvSpec


def _separate_heads(net: MultiHeadMLP) -> list[nn.Sequential]:
    """K ordinary networks: a copy of the trunk plus head k's two layers as nn.Linear."""
    out = []
    for k in range(net.heads):
        hid, last = nn.Linear(*net.head_hidden.weight.shape[1:]), nn.Linear(
            *net.head_out.weight.shape[1:])
        with torch.no_grad():
            hid.weight.copy_(net.head_hidden.weight[k].T)
            hid.bias.copy_(net.head_hidden.bias[k, 0])
            last.weight.copy_(net.head_out.weight[k].T)
            last.bias.copy_(net.head_out.bias[k, 0])
        trunk = nn.Sequential(*[m for m in net.trunk])
        out.append(nn.Sequential(trunk, hid, nn.ReLU(), last).double())
    return out


def test_batched_heads_match_separate_networks_outputs_and_gradients() -> None:
    torch.manual_seed(0)
    k, b, n_in = 4, 16, 7
    net = MultiHeadMLP(n_in, 3, heads=k, hidden=32, shared_layers=2).double()
    x = torch.randn(k, b, n_in, dtype=torch.float64)
    target = torch.randn(k, b, 3, dtype=torch.float64)
    y = net(x)
    loss = ((y - target) ** 2).mean(dim=(1, 2)).sum()
    loss.backward()

    # Reference: K separate networks (the trunk shared by reference), losses added up.
    ref_net = MultiHeadMLP(n_in, 3, heads=k, hidden=32, shared_layers=2).double()
    ref_net.load_state_dict(net.state_dict())
    heads = _separate_heads(ref_net)
    ref_loss = 0.0
    for i, h in enumerate(heads):
        yi = h(x[i])
        torch.testing.assert_close(yi, y[i])
        ref_loss = ref_loss + ((yi - target[i]) ** 2).mean()
    ref_loss.backward()
    for i, h in enumerate(heads):
        torch.testing.assert_close(h[1].weight.grad, net.head_hidden.weight.grad[i].T)
        torch.testing.assert_close(h[1].bias.grad, net.head_hidden.bias.grad[i, 0])
        torch.testing.assert_close(h[3].weight.grad, net.head_out.weight.grad[i].T)
        torch.testing.assert_close(h[3].bias.grad, net.head_out.bias.grad[i, 0])
    for p, q in zip(net.trunk.parameters(), ref_net.trunk.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad)  # trunk: sum of every head's gradient


@pytest.mark.parametrize(("n_out", "last"), [(1, "none"), (4, "tanh"), (1, "relu")])
def test_forward_all_equals_forward_with_repeated_input(n_out: int, last: str) -> None:
    torch.manual_seed(1)
    net = MultiHeadMLP(5, n_out, heads=3, hidden=8, shared_layers=2, last_activation=last)
    x = torch.randn(10, 5)
    torch.testing.assert_close(net.forward_all(x), net(x.expand(3, -1, -1)))
    # rows go in chunks: a chunk that does not divide the rows, and no rows at all
    torch.testing.assert_close(net.forward_all(x, chunk=3), net(x.expand(3, -1, -1)))
    assert net.forward_all(x[:0]).shape == (3, 0, n_out)
    # under bfloat16 autocast as autocast computes it (bfloat16 matmuls, float32 output)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low, ref = net.forward_all(x, chunk=4), net(x.expand(3, -1, -1))
    assert low.dtype == ref.dtype == torch.float32
    torch.testing.assert_close(low, ref, atol=2e-2, rtol=2e-2)
    assert not torch.equal(low, net.forward_all(x))  # it did run in bfloat16


@pytest.mark.parametrize("name", ["tanh", "relu"])
def test_bfloat16_activations_are_torchs(name: str) -> None:
    """The trunk's tanh (in float32) and ReLU (through int16 bits) of a bfloat16 input: the
    same values and gradients as torch's bfloat16 ones, and torch's own in float32."""
    from bher.common.nets.networks import _ReLU, _Tanh

    ours, theirs = {"tanh": (_Tanh(), torch.tanh), "relu": (_ReLU(), torch.relu)}[name]
    x = (torch.randn(64, 32) * 3).to(torch.bfloat16)
    x[0, :3] = torch.tensor([0.0, -0.0, 1e-30])  # zeros of both signs, a tiny value
    x.requires_grad_()
    y = ours(x)
    assert y.dtype == torch.bfloat16
    torch.testing.assert_close(y, theirs(x), rtol=0, atol=0)
    g = torch.randn(64, 32).to(torch.bfloat16)
    (got,) = torch.autograd.grad(y, x, g)
    (want,) = torch.autograd.grad(theirs(x), x, g)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    z = torch.randn(5)
    torch.testing.assert_close(ours(z), theirs(z), rtol=0, atol=0)


def test_q_variance_is_the_variance_of_every_heads_q() -> None:
    from bher.common.nets.policy import make_critic, make_norm

    spec = EnvSpec(obs_dim=6, goal_dim=2, act_dim=3, max_u=2.0, horizon=10)
    torch.manual_seed(0)
    cfg = AgentConfig(heads=5, hidden=16)
    critic, norm = make_critic(spec, cfg), make_norm(spec, cfg)
    o, g, u = torch.randn(23, 6), torch.randn(23, 2), torch.rand(23, 3) * 4 - 2
    q = critic(norm(o, g).expand(5, -1, -1), u.expand(5, -1, -1))  # [K, B]
    want = q.var(dim=0, unbiased=False).detach()
    for chunk in (23, 7, 1024):
        torch.testing.assert_close(q_variance(critic, norm, o, g, u, chunk=chunk), want)


def test_normalizer_against_numpy() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(1000, 4))
    data[:, 3] = 7.0  # constant column: std floors at eps
    norm = Normalizer(4, eps=0.01, clip=5.0)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    np.testing.assert_allclose(norm.mean, data.mean(axis=0), rtol=1e-10)
    std = np.maximum(data.std(axis=0), 0.01)
    np.testing.assert_allclose(norm.std, std, rtol=1e-6)
    # the networks normalize with these statistics (InputNorm): clipped at norm_clip
    net_norm = InputNorm(4, 2, clip_obs=200.0, norm_clip=5.0)
    net_norm.set_stats(norm.torch_stats(), Normalizer(2).torch_stats())
    x = rng.normal(3.0, 20.0, size=(50, 4))
    got = net_norm(torch.as_tensor(x, dtype=torch.float32), torch.zeros(50, 2))[:, :4]
    np.testing.assert_allclose(got.numpy(), np.clip((x - data.mean(0)) / std, -5, 5),
                               rtol=1e-5, atol=1e-5)
    restored = Normalizer(4)
    restored.load_state_dict(norm.state_dict())
    np.testing.assert_array_equal(restored.mean, norm.mean)


def test_policy_rows_use_their_own_heads() -> None:
    torch.manual_seed(2)
    spec = EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, max_u=1.0, horizon=5)
    cfg = AgentConfig(heads=4, hidden=16)
    policy = Policy(spec, cfg)
    o, g = np.random.rand(4, 3), np.random.rand(4, 2)
    heads = np.array([3, 0, 2, 1])
    u = policy.greedy(o, g, heads)
    x = policy.norm(torch.tensor(o, dtype=torch.float32), torch.tensor(g, dtype=torch.float32))
    all_heads = policy.actor(x.expand(4, -1, -1)).detach().numpy()  # [K, n, act]
    for row, k in enumerate(heads):
        np.testing.assert_allclose(u[row], all_heads[k, row], rtol=1e-5, atol=1e-6)
    noisy = policy.act(o, g, heads, explore=True,
                       rngs=[np.random.default_rng(i) for i in range(4)])
    assert noisy.shape == (4, 2) and np.all(np.abs(noisy) <= 1.0)
    assert not np.allclose(noisy, u)


def test_policy_row_weights_follow_new_weights() -> None:
    """The per-row head weights are gathered once per weights: new weights are used at once."""
    torch.manual_seed(3)
    spec = EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, max_u=1.0, horizon=5)
    cfg = AgentConfig(heads=4, hidden=16)
    policy, other = Policy(spec, cfg), Policy(spec, cfg)
    o, g, heads = np.random.rand(4, 3), np.random.rand(4, 2), np.array([3, 0, 2, 1])
    before = policy.greedy(o, g, heads)
    policy.load_weights(other.actor.state_dict(), other.norm.state_dict(), version=1)
    np.testing.assert_allclose(policy.greedy(o, g, heads), other.greedy(o, g, heads), rtol=1e-6)
    assert not np.allclose(before, policy.greedy(o, g, heads))
    np.testing.assert_allclose(policy.greedy(o, g, heads[::-1].copy()),
                               other.greedy(o, g, heads[::-1].copy()), rtol=1e-6)


def test_bfloat16_scoring_ranks_like_float32() -> None:
    """agent.precision bfloat16 also scores Q variance (Algorithm 1) with bfloat16 matmuls:
    the scores keep their order (priorities are drawn from it) and stay close in value."""
    from scipy.stats import spearmanr

    from bher.common.nets.policy import make_critic, make_norm
    from bher.common.types import Transitions
    from bher.replay.scorer import score

    spec = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.0, horizon=50)
    torch.manual_seed(0)
    cfg = AgentConfig(heads=8)
    critic, norm = make_critic(spec, cfg), make_norm(spec, cfg)
    rng = np.random.default_rng(0)
    n = 2048
    tr = Transitions(o=rng.normal(size=(n, 10)).astype(np.float32),
                     g=rng.normal(size=(n, 3)).astype(np.float32),
                     u=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
                     r=np.zeros(n, np.float32), o2=np.zeros((n, 10), np.float32),
                     relabeled=np.ones(n, bool))
    full = score(critic, norm, tr, torch.device("cpu"))
    low = score(critic, norm, tr, torch.device("cpu"), "bfloat16")
    assert low.dtype == full.dtype and not np.array_equal(low, full)  # it did run in bfloat16
    assert spearmanr(full, low).statistic > 0.98
    assert np.median(np.abs(low - full) / full) < 0.05
