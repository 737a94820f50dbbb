"""The multi-head DDPG update on hand-made minibatches."""

import copy
import io

import numpy as np
import pytest
import torch

from bher.common.config.settings import AgentConfig
from bher.common.nets.normalizer import Normalizer
from bher.common.types import Batch, EnvSpec, Transitions
from bher.learner.ddpg import MultiHeadDDPG, _grads
from bher.learner.optim import HeadAdam

SPEC = EnvSpec(obs_dim=3, goal_dim=2, act_dim=2, max_u=1.0, horizon=50)


def _batch(k: int, b: int, seed: int = 0, r: float = -1.0) -> Batch:
    rng = np.random.default_rng(seed)
    tr = Transitions(o=rng.normal(size=(k, b, 3)), g=rng.normal(size=(k, b, 2)),
                     u=rng.uniform(-1, 1, (k, b, 2)), r=np.full((k, b), r),
                     o2=rng.normal(size=(k, b, 3)), relabeled=np.ones((k, b), bool))
    return Batch(tr, np.ones((k, b), np.float32))


def test_every_head_learns_from_its_own_minibatch_only() -> None:
    torch.manual_seed(0)
    agent = MultiHeadDDPG(SPEC, AgentConfig(heads=3, hidden=16), gamma=0.98)
    before = agent.critic.net.head_hidden.weight.detach().clone()
    batch = _batch(3, 8)
    w = batch.weights.copy()
    w[1] = 0.0  # head 1's samples weigh nothing: its critic head must not move
    agent.update(Batch(batch.transitions, w))
    after = agent.critic.net.head_hidden.weight.detach()
    assert not torch.allclose(before[0], after[0]) and not torch.allclose(before[2], after[2])
    torch.testing.assert_close(before[1], after[1])
    assert agent.updates == 1


def test_critic_fits_clipped_targets() -> None:
    """With r = 0 everywhere the target is clipped to <= 0; with r = -1, to >= -1/(1-gamma)."""
    torch.manual_seed(1)
    agent = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=32, action_l2=0.0), gamma=0.5)
    batch = _batch(2, 64, r=-1.0)
    for _ in range(400):
        agent.update(batch)
        agent.update_targets()
    x = agent.norm(torch.tensor(batch.transitions.o, dtype=torch.float32),
                   torch.tensor(batch.transitions.g, dtype=torch.float32))
    q = agent.critic(x, torch.tensor(batch.transitions.u, dtype=torch.float32))
    # fixed point of y = -1 + 0.5 y clipped to [-2, 0] is -2
    assert abs(q.mean().item() + 2.0) < 0.15


@pytest.mark.parametrize("per_head", [True, False])
def test_polyak_target_update(per_head: bool) -> None:
    """Heads move by polyak once per cycle; the shared trunk once per head (polyak^K), as the
    authors' K per-head target updates do, or once with target_trunk_per_head off."""
    cfg = AgentConfig(heads=2, hidden=8, polyak=0.9, target_trunk_per_head=per_head)
    agent = MultiHeadDDPG(SPEC, cfg, gamma=0.98)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(1.0)
    old = [p.clone() for p in agent.actor_target.parameters()]
    agent.update_targets()
    for (name, p), t, o in zip(agent.actor.named_parameters(), agent.actor_target.parameters(),
                               old, strict=True):
        tau = 0.81 if per_head and ".trunk." in name else 0.9
        torch.testing.assert_close(t, tau * o + (1 - tau) * p)


def _agent(update: str, heads: int, seed: int = 0, **kw: object) -> MultiHeadDDPG:
    torch.manual_seed(seed)
    return MultiHeadDDPG(SPEC, AgentConfig(heads=heads, hidden=16, update=update, **kw),
                         gamma=0.98)


def _params(agent: MultiHeadDDPG) -> list[torch.Tensor]:
    return [p.detach().clone() for net in (agent.actor, agent.critic) for p in net.parameters()]


def _trunk_delta(before: MultiHeadDDPG, after: MultiHeadDDPG) -> float:
    """Largest change of a critic trunk parameter."""
    return max((a - b).abs().max().item() for a, b in zip(
        before.critic.net.trunk.parameters(), after.critic.net.trunk.parameters(), strict=True))


def test_one_head_batched_sequential_and_summed_are_the_same_step() -> None:
    """K = 1: one Adam over trunk + head whichever way it is computed."""
    agents = [_agent(mode, heads=1) for mode in ("batched", "sequential", "summed")]
    for i in range(3):
        batch = _batch(1, 16, seed=i)
        stats = [a.update(batch).as_floats() for a in agents]
        for st in stats[1:]:
            assert st == pytest.approx(stats[0], rel=1e-5, abs=1e-6)
    ref = _params(agents[0])
    for other in agents[1:]:
        for p, q in zip(ref, _params(other), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_batched_per_head_gradients_are_each_heads_own() -> None:
    """The batched backward gives, for head k, exactly the trunk gradient of head k's loss
    alone (what the authors' optimizer k sees before it steps)."""
    agent = _agent("batched", heads=3)
    x = torch.randn(3, 8, SPEC.obs_dim + SPEC.goal_dim)
    u = torch.rand(3, 8, SPEC.act_dim) * 2 - 1
    y = -torch.rand(3, 8)
    trunk = agent.critic.net.trunk_probes()
    losses = (agent.critic(x, u, trunk) - y).pow(2).mean(dim=1)
    trunk_grads, _ = _grads(losses.sum(), trunk, agent.critic.net.head_parameters())
    params = agent.critic.net.trunk_parameters()
    for k in range(3):
        loss = (agent.critic.forward_head(x[k], u[k], k) - y[k]).pow(2).mean()
        own = torch.autograd.grad(loss, params)
        for g_batched, g_own in zip(trunk_grads, own, strict=True):
            torch.testing.assert_close(g_batched[k], g_own)


def test_head_adam_step_all_equals_k_head_steps_with_the_same_gradients() -> None:
    torch.manual_seed(5)
    k = 4
    trunk = [torch.randn(6, 5), torch.randn(6)]
    heads = [torch.randn(k, 5, 3), torch.randn(k, 1, 3)]
    a = HeadAdam([t.clone() for t in trunk], [h.clone() for h in heads], k, lr=0.01)
    b = HeadAdam([t.clone() for t in trunk], [h.clone() for h in heads], k, lr=0.01)
    for _ in range(3):
        tg = [torch.randn(k, 6, 5), torch.randn(k, 6)]
        hg = [torch.randn(k, 5, 3), torch.randn(k, 1, 3)]
        a.step_all(tg, hg)
        b.begin_update()
        for i in range(k):
            b.step_head(i, [g[i] for g in tg], hg)
    for p, q in zip(a.trunk + a.heads, b.trunk + b.heads, strict=True):
        torch.testing.assert_close(p, q)


def test_trunk_takes_k_adam_steps_per_update_unless_summed() -> None:
    """Adam's first step moves a parameter by at most lr: the trunk moves up to K * lr with one
    optimizer per head, at most lr with the summed step."""
    lr, k = 1e-3, 4
    batch = _batch(k, 16)
    moved = {}
    for mode in ("batched", "sequential", "summed"):
        agent = _agent(mode, heads=k, critic_lr=lr)
        before = copy.deepcopy(agent)
        agent.update(batch)
        moved[mode] = _trunk_delta(before, agent)
    assert moved["summed"] <= lr * 1.001
    assert moved["batched"] > 2 * lr and moved["sequential"] > 2 * lr
    assert moved["batched"] <= k * lr * 1.001


def test_batched_and_sequential_differ_from_summed_and_stay_close_to_each_other() -> None:
    """K > 1: the per-head forms move apart from the summed step; batched and sequential
    differ only by when head k's gradient is taken, so they stay much closer."""
    agents = {m: _agent(m, heads=3) for m in ("batched", "sequential", "summed")}
    for i in range(5):
        batch = _batch(3, 16, seed=i)
        for a in agents.values():
            a.update(batch)

    def dist(a: str, b: str) -> float:
        return max((p - q).abs().max().item()
                   for p, q in zip(_params(agents[a]), _params(agents[b]), strict=True))

    assert dist("batched", "summed") > 1e-3
    assert dist("sequential", "summed") > 1e-3
    assert 0 < dist("batched", "sequential") < 0.5 * dist("batched", "summed")


@pytest.mark.parametrize("update", ["batched", "sequential", "summed"])
def test_state_dict_round_trip(update: str) -> None:
    """Networks, targets, every optimizer state and the normalizer come back whole."""
    torch.manual_seed(3)
    a = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8, update=update), gamma=0.98)
    o_stats, g_stats = Normalizer(3), Normalizer(2)
    o_stats.update(np.random.rand(10, 3))
    g_stats.update(np.random.rand(10, 2))
    a.set_normalizer(o_stats.state_dict(), g_stats.state_dict())
    a.update(_batch(2, 4))
    b = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8, update=update), gamma=0.98)
    buf = io.BytesIO()  # through bytes, as a checkpoint file does (no shared tensors)
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=True))
    batch = _batch(2, 4, seed=9)
    sa, sb = a.update(batch), b.update(batch)
    assert sa.as_floats() == sb.as_floats() and b.updates == 2


@pytest.mark.parametrize("update", ["batched", "sequential", "summed"])
def test_bfloat16_update_follows_the_float32_one(update: str) -> None:
    """agent.precision bfloat16: the same update with bfloat16 matmuls. Parameters, optimizer
    state and losses stay float32, every head still learns from its own minibatch only, and
    after a few steps the parameters moved as the float32 run's did, but for Adam's sign
    flips where a gradient is near zero (at most 2 lr per step for one element)."""
    ref, low = _agent(update, heads=3), _agent(update, heads=3, precision="bfloat16")
    start = _params(ref)
    for i in range(3):
        batch = _batch(3, 32, seed=i)
        w = batch.weights.copy()
        w[1] = 0.0  # head 1 must not move, in either precision
        st_ref, st_low = (a.update(Batch(batch.transitions, w)).as_floats() for a in (ref, low))
        assert st_low == pytest.approx(st_ref, rel=0.05, abs=0.02)
    for p0, p, q in zip(start, _params(ref), _params(low), strict=True):
        assert q.dtype == torch.float32
        moved = (p - p0).abs().mean().item()
        assert (q - p).abs().mean().item() <= 0.2 * moved + 1e-6
        assert (q - p).abs().max().item() <= 2 * 1e-3 * 3 + 1e-5
    head = low.critic.net.head_hidden.weight.detach()
    torch.testing.assert_close(head[1], start[len(list(ref.actor.parameters())) + 4][1])


@pytest.mark.parametrize("update", ["batched", "sequential", "summed"])
def test_bfloat16_actor_learns_through_the_stepped_critic(update: str) -> None:
    """The critic steps before the actor, and the actor's step goes through the stepped
    critic: autocast's cached bfloat16 weights from before the critic's step must not be
    used. With a critic that moves far in its step, the bfloat16 actor must move as the
    float32 one does, not as one whose critic did not move (critic_lr 0)."""
    def actor_delta(precision: str, critic_lr: float) -> torch.Tensor:
        agent = _agent(update, heads=2, precision=precision, critic_lr=critic_lr)
        before = torch.cat([p.detach().flatten().clone() for p in agent.actor.parameters()])
        agent.update(_batch(2, 32, seed=3))
        return torch.cat([p.detach().flatten() for p in agent.actor.parameters()]) - before

    ref, low, frozen = actor_delta("float32", 0.5), actor_delta("bfloat16", 0.5), \
        actor_delta("float32", 0.0)
    assert (ref - frozen).norm() > 0.5 * ref.norm()  # the critic's step matters here
    assert (low - ref).norm() < 0.25 * (frozen - ref).norm()


def test_bfloat16_target_copies_follow_the_targets() -> None:
    """Under bfloat16 the targets' weights are cast once per target update, not per use: the
    cast copies must equal the targets as autocast would cast them (all but the float32
    output layers), after the start, every target update and a checkpoint's load, and the
    update must compute with them exactly what autocast computes with the targets."""
    agent = _agent("batched", heads=2, precision="bfloat16")

    def check() -> None:
        assert agent._targets_cast is not None
        for cast, target in zip(agent._targets_cast, (agent.actor_target, agent.critic_target),
                                strict=True):
            for (name, c), t in zip(cast.named_parameters(), target.parameters(), strict=True):
                want = t if ".head_out." in name else t.to(torch.bfloat16)
                assert c.dtype == want.dtype and torch.equal(c, want), name

    check()
    agent.update(_batch(2, 8))
    agent.update_targets()
    check()
    other = _agent("batched", heads=2, seed=1, precision="bfloat16")
    other.load_state_dict(agent.state_dict())
    agent = other
    check()
    x2 = torch.randn(2, 8, SPEC.obs_dim + SPEC.goal_dim)
    with agent._precision(), torch.no_grad():
        a, c = agent._targets_cast
        torch.testing.assert_close(c(x2, a(x2)), agent.critic_target(x2, agent.actor_target(x2)),
                                   rtol=0, atol=0)
    assert _agent("batched", heads=2)._targets_cast is None  # float32 needs no copies


def test_bfloat16_does_reach_the_matmuls() -> None:
    """Under agent.precision bfloat16 the critic's forward really runs in bfloat16 (a
    silently float32 'bfloat16' mode would pass the closeness test above)."""
    agent = _agent("batched", heads=2, precision="bfloat16")
    x = torch.zeros(8, SPEC.obs_dim + SPEC.goal_dim + SPEC.act_dim)
    u = torch.zeros(2, 4, SPEC.act_dim)
    with agent._precision():
        assert agent.critic.net.trunk(x).dtype == torch.bfloat16
        # ... but Q leaves the float32 output layer: bfloat16 would round Q ~ -20 by 0.06
        assert agent.critic(x[:, :-SPEC.act_dim].reshape(2, 4, -1), u).dtype == torch.float32
    assert agent.critic.net.trunk(x).dtype == torch.float32


def test_update_leaves_its_figures_on_the_device_and_skips_unchanged_statistics(
        monkeypatch) -> None:
    """On a GPU nothing but the minibatch may cross to the host per update: the losses stay
    0-d tensors on the learner's device (read once per epoch), and statistics that did not
    change since the last minibatch are not copied to the device again."""
    agent = _agent("batched", heads=2, device="cpu")  # the configured device, explicitly
    st = agent.update(_batch(2, 8))
    assert all(isinstance(v, torch.Tensor) and v.dim() == 0 and v.device == agent.device
               for v in st)
    pushes = []
    monkeypatch.setattr(agent.norm, "set_stats", lambda *a: pushes.append(a))
    o, g = Normalizer(3, 0.01, 5.0), Normalizer(2, 0.01, 5.0)
    o.update(np.ones((4, 3)))
    g.update(np.ones((4, 2)))
    agent.set_normalizer(o.state_dict(), g.state_dict())
    agent.set_normalizer(o.state_dict(), g.state_dict())  # the same cycle's next minibatch
    assert len(pushes) == 1
    o.update(np.zeros((1, 3)))
    agent.set_normalizer(o.state_dict(), g.state_dict())
    assert len(pushes) == 2
