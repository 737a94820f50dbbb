"""The fast acting path gives what the torch path gave: greedy actions against the torch actor
head by head, exploration draws in the same order, the same episodes from the same seeds, and
the leaner env step paths against the code they replaced."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from bher.actor.rollout import Rollouts
from bher.common.config.settings import AgentConfig
from bher.common.envs.base import sparse_reward
from bher.common.envs.registry import make_env
from bher.common.nets.policy import Policy
from bher.common.types import EnvSpec

SPEC = EnvSpec(obs_dim=10, goal_dim=3, act_dim=4, max_u=1.5, horizon=5)


def _torch_greedy(policy: Policy, o: np.ndarray, g: np.ndarray, heads: np.ndarray) -> np.ndarray:
    """The reference: InputNorm, then Actor.forward_head of each row's head, in torch."""
    with torch.no_grad():
        x = policy.norm(torch.as_tensor(o, dtype=torch.float32),
                        torch.as_tensor(g, dtype=torch.float32))
        return np.stack([policy.actor.forward_head(x[i:i + 1], int(k))[0].numpy()
                         for i, k in enumerate(heads)])


def _reference_act(policy: Policy, o: np.ndarray, g: np.ndarray, heads: np.ndarray,
                   explore: bool, rngs: list[np.random.Generator], slots: Any = None
                   ) -> np.ndarray:
    """Policy.act in torch, row by row: row i's noise, random action and mask from rngs[i]."""
    u = _torch_greedy(policy, o, g, heads)
    if explore:
        max_u, out = policy.spec.max_u, []
        for ui, rng in zip(u, rngs, strict=True):
            noisy = np.clip(ui + policy.cfg.noise_eps * max_u * rng.standard_normal(ui.shape),
                            -max_u, max_u)
            random_u = rng.uniform(-max_u, max_u, ui.shape)
            out.append(random_u if rng.random() < policy.cfg.random_eps else noisy)
        u = np.stack(out)
    return u.astype(np.float32)


def _random_policy(seed: int, spec: EnvSpec = SPEC, **cfg: Any) -> Policy:
    """Random weights with non-zero biases and non-trivial normalizer statistics."""
    torch.manual_seed(seed)
    policy = Policy(spec, AgentConfig(heads=8, hidden=32, init="torch", **cfg))
    with torch.no_grad():
        norm = policy.norm
        for mean, std in ((norm.o_mean, norm.o_std), (norm.g_mean, norm.g_std)):
            mean.normal_(0.0, 2.0)
            std.uniform_(0.1, 3.0)
    return policy


@pytest.mark.parametrize("trunk", ["authors", "relu"])
@pytest.mark.parametrize("shared_layers", [0, 1, 2])
def test_greedy_equals_torch_actor_per_head(trunk: str, shared_layers: int) -> None:
    policy = _random_policy(0, trunk=trunk, shared_layers=shared_layers)
    rng = np.random.default_rng(0)
    heads = np.array([3, 3, 0, 7, 1, 1, 1, 5, 2, 0, 6, 4])  # runs, repeats, every head
    o = rng.normal(0.0, 5.0, (len(heads), SPEC.obs_dim))
    g = rng.normal(0.0, 5.0, (len(heads), SPEC.goal_dim))
    o[0, 0], g[1, 2] = 500.0, -300.0  # past clip_obs; many more land past norm_clip
    u = policy.greedy(o, g, heads)
    assert u.dtype == np.float32 and u.shape == (len(heads), SPEC.act_dim)
    np.testing.assert_allclose(u, _torch_greedy(policy, o, g, heads), rtol=0, atol=1e-5)
    o = rng.normal(0.0, 5.0, (24, SPEC.obs_dim))
    g = rng.normal(0.0, 5.0, (24, SPEC.goal_dim))
    # a row per head (batched over the heads, in order or gathered), runs of one head (a
    # matmul per run, also past the row count where BLAS would start threads), a single row
    for layout in (np.arange(8), np.array([7, 0, 5, 1]), heads[::-1].copy(), np.full(5, 6),
                   np.repeat(np.arange(8), 3), np.array([2])):
        n = len(layout)
        np.testing.assert_allclose(policy.greedy(o[:n], g[:n], layout),
                                   _torch_greedy(policy, o[:n], g[:n], layout), rtol=0,
                                   atol=1e-5)


def test_greedy_rejects_heads_out_of_range() -> None:
    policy = _random_policy(1)
    with pytest.raises(ValueError, match="not in"):
        policy.greedy(np.zeros((2, 10)), np.zeros((2, 3)), np.array([0, 8]))


def test_greedy_follows_load_weights() -> None:
    policy, other = _random_policy(2), _random_policy(3)
    o, g, heads = np.random.rand(8, 10), np.random.rand(8, 3), np.array([1, 1, 4, 0])
    before = policy.greedy(o[:4], g[:4], heads)
    with torch.no_grad():
        other.actor.net.head_out.bias[4] += 1.0
        other.norm.g_mean += 0.5
    policy.load_weights(other.actor.state_dict(), other.norm.state_dict(), version=1)
    after = policy.greedy(o[:4], g[:4], heads)
    np.testing.assert_allclose(after, _torch_greedy(other, o[:4], g[:4], heads), rtol=0,
                               atol=1e-5)
    assert not np.allclose(after, before)
    np.testing.assert_allclose(policy.greedy(o, g, np.arange(8)),
                               _torch_greedy(other, o, g, np.arange(8)), rtol=0, atol=1e-5)


def test_act_draws_each_row_from_its_own_generator() -> None:
    """Noise, random actions and the mask of row i come from rngs[i] alone, in that order: the
    actions equal the row-by-row reference and each generator is left in the same state."""
    policy = _random_policy(4)
    o, g = np.random.rand(8, 10).astype(np.float32), np.random.rand(8, 3).astype(np.float32)
    heads = np.array([0, 1, 2, 3, 4, 5, 6, 7])
    for explore in (True, False):
        rngs = [np.random.default_rng(i) for i in range(8)]
        ref_rngs = [np.random.default_rng(i) for i in range(8)]
        for _ in range(20):
            u = policy.act(o, g, heads, explore, rngs)
            ref = _reference_act(policy, o, g, heads, explore, ref_rngs)
            assert u.dtype == np.float32 and u.shape == ref.shape
            np.testing.assert_allclose(u, ref, rtol=0, atol=1e-5)
            assert np.all(np.abs(u) <= SPEC.max_u)
        assert [r.bit_generator.state for r in rngs] == [r.bit_generator.state
                                                         for r in ref_rngs]
    # a row's actions do not depend on the other rows' generators
    a = policy.act(o, g, heads, True, [np.random.default_rng(i) for i in range(8)])
    b = policy.act(o, g, heads, True, [np.random.default_rng(i if i == 3 else 100 + i)
                                       for i in range(8)])
    np.testing.assert_array_equal(a[3], b[3])
    assert not np.array_equal(a[4], b[4])
    with pytest.raises(ValueError, match="generators"):
        policy.act(o, g, heads, True, rngs[:3])


def test_a_row_acts_alike_whatever_rows_share_its_process() -> None:
    """With its slot in the full layout, a row's greedy action is the same bits computed with
    all 8 rows, with its neighbours, alone, or scattered (the trunk's matmul result depends
    on the number of rows it runs with: the slots keep that number the run's)."""
    from bher.common.nets.policy import RowSlots

    policy = _random_policy(8, shared_layers=2)
    o, g = np.random.rand(8, 10).astype(np.float32), np.random.rand(8, 3).astype(np.float32)
    heads = np.arange(8)
    full = policy.greedy(o, g, heads)
    for rows in ([0, 1, 2, 3], [4, 5, 6, 7], [2, 3], [5], [1, 6, 7]):
        idx = np.array(rows)
        part = policy.greedy(o[idx], g[idx], heads[idx], RowSlots(idx, 8))
        np.testing.assert_array_equal(part, full[idx])
    with pytest.raises(ValueError, match="slots"):
        policy.greedy(o[:2], g[:2], heads[:2], RowSlots(np.array([3, 3]), 8))
    with pytest.raises(ValueError, match="slots"):
        policy.greedy(o[:2], g[:2], heads[:2], RowSlots(np.array([7, 8]), 8))


@pytest.mark.parametrize("name", ["Point2DLargeEnv", "SawyerReach"])
def test_rollout_episodes_as_before(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rollouts with a fixed seed: the same episodes as with the torch policy."""
    def run(reference: bool) -> tuple[list[Any], dict[str, Any]]:
        envs = [make_env(name) for _ in range(4)]
        spec = EnvSpec(envs[0].observation_dim, envs[0].goal_dim, envs[0].action_dim,
                       envs[0].max_u, envs[0].max_episode_steps)
        policy = _random_policy(6, spec)
        if reference:
            monkeypatch.setattr(policy, "act", lambda *a: _reference_act(policy, *a))
        worker = Rollouts(envs, policy, [2, 0, 0, 7], seed=11)
        out = [worker.generate(explore=True), worker.generate(explore=False),
               worker.generate(explore=True, random_actions=True)]
        worker.close()
        return out, [r.bit_generator.state for r in worker.noise + worker.warmup_rngs]

    new, new_state = run(reference=False)
    ref, ref_state = run(reference=True)
    assert new_state == ref_state
    for a, b in zip(new, ref, strict=True):
        for field in ("o", "ag", "g", "u", "success"):
            x, y = getattr(a, field), getattr(b, field)
            assert x.shape == y.shape and x.dtype == y.dtype == np.float32
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-4, err_msg=field)
        np.testing.assert_array_equal(a.success, b.success)
        np.testing.assert_array_equal(a.g, b.g)  # goals come from the envs' own streams


def _reference_sawyer_step(env: Any, action: np.ndarray) -> Any:
    """_MocapSawyer.step and _settle as they were (np.clip, tuples, np.linalg.norm)."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    d = env._data
    d.mocap_pos[0] = np.clip(env._move(a), env.HAND_LOW, env.HAND_HIGH)
    d.mocap_quat[0] = (1.0, 0.0, 1.0, 0.0)
    d.ctrl[:] = (1.0, -1.0)
    env._mujoco.mj_step(env._model, d, nstep=env.SUBSTEPS)
    env._t += 1
    obs = env._obs()
    dist = np.linalg.norm(obs["achieved_goal"] - env._goal, axis=-1)
    reward = float(-np.asarray(dist >= env.THRESHOLD, dtype=np.float32))
    return obs, reward, False, env._t >= env.max_episode_steps, {"is_success": reward + 1.0}


def test_sawyer_reach_step_is_unchanged() -> None:
    env, ref = make_env("SawyerReach", seed=3), make_env("SawyerReach", seed=3)
    rng = np.random.default_rng(0)
    for _ in range(2):
        np.testing.assert_array_equal(env.reset()["desired_goal"], ref.reset()["desired_goal"])
        for _ in range(env.max_episode_steps):
            a = rng.uniform(-1.5, 1.5, 2)  # some past the action bound
            got, want = env.step(a), _reference_sawyer_step(ref, a)
            for k in want[0]:
                np.testing.assert_array_equal(got[0][k], want[0][k])
            assert got[1:] == want[1:]
    env.close()
    ref.close()


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int64])
@pytest.mark.parametrize("inclusive", [False, True])
def test_sparse_reward_equals_the_norm_formula(dtype: Any, inclusive: bool) -> None:
    rng = np.random.default_rng(1)
    ag = (rng.normal(0, 1, (500, 3)) * (3 if dtype is np.int64 else 1)).astype(dtype)
    g = (rng.normal(0, 1, (500, 3)) * (3 if dtype is np.int64 else 1)).astype(dtype)
    d = np.linalg.norm(ag - g, axis=-1)
    threshold = float(np.median(d))
    fail = d > threshold if inclusive else d >= threshold
    want = -np.asarray(fail, dtype=np.float32)
    got = sparse_reward(ag, g, threshold, inclusive)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want)
    assert np.signbit(got).tolist() == np.signbit(want).tolist()
    for i in range(5):  # one goal at a time, as an env step asks
        assert float(sparse_reward(ag[i], g[i], threshold, inclusive)) == float(want[i])
