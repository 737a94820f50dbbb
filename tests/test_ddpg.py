"""The multi-head DDPG update on hand-made minibatches."""

import io

import numpy as np
import torch

from bher.common.config import AgentConfig
from bher.common.normalizer import Normalizer
from bher.common.types import Batch, EnvSpec, Transitions
from bher.learner.ddpg import MultiHeadDDPG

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


def test_polyak_target_update() -> None:
    agent = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8, polyak=0.9), gamma=0.98)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(1.0)
    old = [p.clone() for p in agent.actor_target.parameters()]
    agent.update_targets()
    for p, t, o in zip(agent.actor.parameters(), agent.actor_target.parameters(), old,
                       strict=True):
        torch.testing.assert_close(t, 0.9 * o + 0.1 * p)


def test_state_dict_round_trip() -> None:
    torch.manual_seed(3)
    a = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8), gamma=0.98)
    o_stats, g_stats = Normalizer(3), Normalizer(2)
    o_stats.update(np.random.rand(10, 3))
    g_stats.update(np.random.rand(10, 2))
    a.set_normalizer(o_stats.state_dict(), g_stats.state_dict())
    a.update(_batch(2, 4))
    b = MultiHeadDDPG(SPEC, AgentConfig(heads=2, hidden=8), gamma=0.98)
    buf = io.BytesIO()  # through bytes, as a checkpoint file does (no shared tensors)
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b.load_state_dict(torch.load(buf, weights_only=False))
    batch = _batch(2, 4, seed=9)
    sa, sb = a.update(batch), b.update(batch)
    assert sa == sb and b.updates == 2
