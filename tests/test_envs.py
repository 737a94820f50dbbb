"""Tests of bher.common.envs.registry: the GoalEnv interface, rewards versus is_success, seeding."""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pytest

from bher.common.envs.base import GoalEnv, UnknownEnvironmentError, env_spec
from bher.common.envs.gym_goal import GymGoalEnv
from bher.common.envs.point2d import Point2DLargeEnv
from bher.common.envs.registry import PAPER_ENVS, canonical_name, make_env, spec_for

ENVS = [*PAPER_ENVS, "reach-v3", "door-open-v3", "FetchPush-v4", "PointMaze_UMaze-v3"]
# Success threshold on ||ag - g|| (None: HandManipulatePenRotate, a rotation goal).
THRESHOLDS: dict[str, float | None] = {
    "Point2DLargeEnv": 1.0,
    "Reacher": 0.02,
    "FetchReach": 0.05,
    "SawyerReach": 0.06,
    "SawyerDoor": 0.02,
    "reach-v3": 0.05,
    "door-open-v3": 0.08,
    "HandReach": 0.01,
    "HandManipulatePenRotate": None,
    "FetchPush-v4": 0.05,
    "PointMaze_UMaze-v3": 0.45,
}
T = 50


class Rollout(NamedTuple):
    env: GoalEnv
    obs: list[dict[str, np.ndarray]]  # T + 1 observations
    rewards: np.ndarray  # [T]
    success: np.ndarray  # [T]
    infos: list[dict[str, Any]]
    terminated: list[bool]
    truncated: list[bool]

    def ag(self) -> np.ndarray:  # achieved goals after each step, [T, goal_dim]
        return np.stack([o["achieved_goal"] for o in self.obs[1:]])

    def g(self) -> np.ndarray:  # desired goals of each step, [T, goal_dim]
        return np.stack([o["desired_goal"] for o in self.obs[1:]])


@pytest.fixture(scope="module", params=ENVS)
def rollout(request: pytest.FixtureRequest) -> Any:
    env = make_env(request.param, seed=0)
    rng = np.random.default_rng(0)
    obs, rewards, infos, term, trunc = [env.reset()], [], [], [], []
    for _ in range(env.max_episode_steps):
        o, r, te, tr, info = env.step(rng.uniform(-env.max_u, env.max_u, env.action_dim))
        obs.append(o)
        rewards.append(r)
        infos.append(info)
        term.append(te)
        trunc.append(tr)
    success = np.array([info["is_success"] for info in infos])
    yield Rollout(env, obs, np.array(rewards), success, infos, term, trunc)
    env.close()


def test_interface_and_shapes(rollout: Rollout) -> None:
    env = rollout.env
    assert isinstance(env, GoalEnv)
    # the registry's dimensions, read without a simulator by the learner, are the env's own
    assert spec_for(env.name) == env_spec(env)
    assert env.name == canonical_name(env.name)
    assert env.max_episode_steps == T and env.max_u > 0
    dims = {"observation": env.observation_dim, "achieved_goal": env.goal_dim,
            "desired_goal": env.goal_dim}
    for o in rollout.obs:
        assert set(o) == set(dims)
        for key, dim in dims.items():
            assert o[key].shape == (dim,), key
            assert o[key].dtype in (np.float32, np.float64), key


def test_episode_has_exactly_T_steps(rollout: Rollout) -> None:
    assert len(rollout.obs) == T + 1
    assert rollout.truncated == [False] * (T - 1) + [True]
    assert not any(rollout.terminated)


def test_reward_agrees_with_is_success(rollout: Rollout) -> None:
    env, ag, g = rollout.env, rollout.ag(), rollout.g()
    assert set(np.unique(rollout.success)) <= {0.0, 1.0}
    single = np.array([env.compute_reward(a, b) for a, b in zip(ag, g, strict=True)])
    batched = env.compute_reward(ag, g)
    assert batched.shape == (T,) and batched.dtype == np.float32
    np.testing.assert_array_equal(batched, single)
    np.testing.assert_array_equal(batched == 0.0, rollout.success == 1.0)
    np.testing.assert_array_equal(batched, rollout.rewards.astype(np.float32))


def test_success_case_is_rewarded(rollout: Rollout) -> None:
    env, g = rollout.env, rollout.g()
    np.testing.assert_array_equal(env.compute_reward(g, g.copy()), np.zeros(T, np.float32))
    ag = rollout.ag()
    np.testing.assert_array_equal(env.compute_reward(ag, ag.copy()), np.zeros(T, np.float32))
    threshold = THRESHOLDS[rollout.env.name]
    if threshold is None:
        return  # rotation goal: see test_pen_rotation_goal
    rng = np.random.default_rng(1)
    direction = rng.normal(size=g.shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    near = env.compute_reward(g + 0.5 * threshold * direction, g)
    far = env.compute_reward(g + 2.0 * threshold * direction, g)
    np.testing.assert_array_equal(near, np.zeros(T, np.float32))
    np.testing.assert_array_equal(far, -np.ones(T, np.float32))


def test_compute_reward_is_vectorized(rollout: Rollout) -> None:
    env, ag, g = rollout.env, rollout.ag(), rollout.g()
    rng = np.random.default_rng(2)
    # mix of real pairs, identical pairs and goals swapped between steps: both outcomes occur
    a = np.concatenate([ag[:4], g[:4], ag[rng.permutation(T)[:4]]])
    b = np.concatenate([g[:4], g[:4], ag[:4]])
    single = np.array([env.compute_reward(x, y) for x, y in zip(a, b, strict=True)])
    flat = env.compute_reward(a, b)
    grid = env.compute_reward(a.reshape(3, 4, -1), b.reshape(3, 4, -1))
    assert flat.shape == (12,) and grid.shape == (3, 4)
    assert flat.dtype == np.float32 and grid.dtype == np.float32
    np.testing.assert_array_equal(flat, single)
    np.testing.assert_array_equal(grid.reshape(-1), single)
    assert set(np.unique(single)) <= {0.0, -1.0}


def test_same_seed_same_first_observation(rollout: Rollout) -> None:
    env = rollout.env
    first, again = env.reset(seed=3), env.reset(seed=3)
    envs = [make_env(env.name, seed=3), make_env(env.name)]
    try:
        fresh, fresh_too = envs[0].reset(), envs[1].reset(seed=3)
    finally:
        for other in envs:
            other.close()
    for key in first:
        np.testing.assert_array_equal(fresh[key], fresh_too[key])
        # re-resetting one instance: MuJoCo solver state carried over in gymnasium-robotics'
        # hand-manipulation reset leaves ~1e-14 differences; fresh instances are exact
        np.testing.assert_allclose(first[key], again[key], rtol=0, atol=1e-12)
        np.testing.assert_allclose(first[key], fresh[key], rtol=0, atol=1e-12)
    assert not np.array_equal(env.reset(seed=4)["desired_goal"], first["desired_goal"])


def test_unknown_name_lists_known_names() -> None:
    with pytest.raises(UnknownEnvironmentError) as info:
        make_env("NoSuchEnv-v0")
    assert isinstance(info.value, ValueError)
    for name in PAPER_ENVS:
        assert name in str(info.value)
    assert "gymnasium" in str(info.value)


PLUGIN = """
import gymnasium as gym

gym.register(id="PluginReach-v0", max_episode_steps=50, kwargs={"reward_type": "sparse"},
             entry_point="gymnasium_robotics.envs.fetch.reach:MujocoFetchReachEnv")
"""


def test_third_party_goal_envs_load_as_gymnasium_users_expect(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A package that registers an env on import: named as module:EnvId (gym.make's form), or
    imported first through env_packages (rl-zoo's --gym-packages); a wrong package is an
    UnknownEnvironmentError naming it."""
    (tmp_path / "bher_plugin_envs.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(UnknownEnvironmentError):
        make_env("PluginReach-v0")  # nothing imported its package yet
    env = make_env("bher_plugin_envs:PluginReach-v0", seed=0)
    assert (env.observation_dim, env.goal_dim, env.action_dim) == (10, 3, 4)
    assert env.name == "bher_plugin_envs:PluginReach-v0"
    env.close()
    make_env("PluginReach-v0", packages="bher_plugin_envs").close()
    with pytest.raises(UnknownEnvironmentError, match="no_such_env_pkg"):
        make_env("FetchReach", packages="no_such_env_pkg")
    with pytest.raises(UnknownEnvironmentError, match="no_such_env_pkg"):
        make_env("no_such_env_pkg:Reach-v0")


@pytest.mark.parametrize("env_id", ["CartPole-v1", "FetchReachDense-v4"])
def test_non_goal_or_dense_gym_env_is_rejected(env_id: str) -> None:
    with pytest.raises(ValueError, match="not a goal env|dense"):
        make_env(env_id)


def test_canonical_name() -> None:
    assert canonical_name("FetchReach-v4") == "FetchReach"
    assert canonical_name("HandReach-v3") == "HandReach"
    assert canonical_name("HandManipulatePenRotate-v1") == "HandManipulatePenRotate"
    assert canonical_name("Reacher-v5") == "Reacher"
    assert canonical_name("FetchPush-v4") == "FetchPush-v4"
    for name in PAPER_ENVS:
        assert canonical_name(name) == name


def test_point2d_rules_by_hand() -> None:
    env = Point2DLargeEnv(seed=5)
    obs = env.reset()
    pos, goal = obs["observation"], obs["desired_goal"]
    assert np.all(np.abs(pos) <= 4.0) and np.all(np.abs(goal) <= 4.0)
    np.testing.assert_array_equal(obs["achieved_goal"], pos)
    o, r, _, _, info = env.step(np.array([5.0, -0.25]))  # x clipped to +1
    expected = np.clip(pos + np.array([1.0, -0.25]), -4.0, 4.0)
    np.testing.assert_allclose(o["observation"], expected)
    np.testing.assert_array_equal(o["desired_goal"], goal)
    assert info["is_success"] == float(np.linalg.norm(expected - goal) < 1.0) == r + 1.0
    for _ in range(8):
        o, *_ = env.step(np.array([-3.0, 7.0]))
    np.testing.assert_array_equal(o["observation"], [-4.0, 4.0])  # arena clip
    g = np.zeros(2)
    assert env.compute_reward(np.array([0.999, 0.0]), g) == 0.0
    assert env.compute_reward(np.array([1.0, 0.0]), g) == -1.0
    assert env.compute_reward(np.array([0.6, -0.8001]), g) == -1.0
    # scripted policy reaches the goal: success is reported by step
    obs = env.reset()
    for _ in range(T):
        obs, r, _, _, info = env.step(obs["desired_goal"] - obs["achieved_goal"])
    assert info["is_success"] == 1.0 and r == 0.0


def test_fetch_reach_scripted_success() -> None:
    env = make_env("FetchReach", seed=0)
    obs, successes = env.reset(), []
    for _ in range(T):
        action = np.zeros(env.action_dim)
        action[:3] = np.clip(10.0 * (obs["desired_goal"] - obs["achieved_goal"]), -1, 1)
        obs, r, _, _, info = env.step(action)
        successes.append(info["is_success"])
        assert (env.compute_reward(obs["achieved_goal"], obs["desired_goal"]) == 0) == (
            info["is_success"] == 1.0)
    env.close()
    assert successes[-1] == 1.0


def _reacher_ik_policy(obs: dict[str, np.ndarray]) -> np.ndarray:
    """PD torques toward the two-link inverse kinematics solution nearest the current pose."""
    o = obs["observation"]
    q = np.arctan2(o[2:4], o[0:2])
    gx, gy = obs["desired_goal"]
    l1, l2 = 0.1, 0.11
    c2 = np.clip((gx * gx + gy * gy - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1, 1)
    best = None
    for sign in (1.0, -1.0):
        t2 = sign * np.arccos(c2)
        t1 = np.arctan2(gy, gx) - np.arctan2(l2 * np.sin(t2), l1 + l2 * np.cos(t2))
        err = np.angle(np.exp(1j * (np.array([t1, t2]) - q)))
        if best is None or np.abs(err).sum() < np.abs(best).sum():
            best = err
    assert best is not None
    return np.clip(10.0 * best - 1.0 * o[4:6], -1.0, 1.0)


def test_reacher_is_the_authors_task() -> None:
    env: Any = make_env("Reacher", seed=0)
    assert (env.observation_dim, env.goal_dim, env.action_dim) == (8, 2, 2)
    obs, successes = env.reset(), []
    mj = env._mj
    np.testing.assert_array_equal(obs["desired_goal"], mj.get_body_com("target")[:2])
    for episode in range(20):
        obs = env.reset() if episode else obs
        for _ in range(T):
            obs, r, _, _, info = env.step(_reacher_ik_policy(obs))
            np.testing.assert_array_equal(obs["observation"][6:], obs["achieved_goal"])
            np.testing.assert_array_equal(obs["achieved_goal"], mj.get_body_com("fingertip")[:2])
        successes.append(info["is_success"])
    env.close()
    assert np.mean(successes) >= 0.9
    g = np.zeros(2)
    assert env.compute_reward(np.array([0.02, 0.0]), g) == 0.0  # <= 0.02 succeeds
    assert env.compute_reward(np.array([0.0201, 0.0]), g) == -1.0


def test_sawyer_reach_is_the_authors_xy_task() -> None:
    env: Any = make_env("SawyerReach", seed=0)
    assert (env.observation_dim, env.goal_dim, env.action_dim, env.max_u) == (3, 3, 2, 1.0)
    goals = np.stack([env.reset()["desired_goal"] for _ in range(200)])
    assert np.all(goals[:, 2] == 0.055)
    assert goals[:, 0].min() >= -0.2 and goals[:, 0].max() <= 0.2
    assert goals[:, 1].min() >= 0.55 and goals[:, 1].max() <= 0.75
    assert np.ptp(goals[:, 0]) > 0.3 and np.ptp(goals[:, 1]) > 0.15  # spread over the box
    obs = env.reset()
    np.testing.assert_allclose(obs["observation"], [0.0, 0.55, 0.055], atol=0.006)
    np.testing.assert_array_equal(obs["observation"], obs["achieved_goal"])
    for _ in range(20):  # pushing past the box: the hand stays inside it, z held
        obs, *_ = env.step(np.array([-5.0, 5.0]))
    np.testing.assert_allclose(obs["observation"][:2], [-0.2, 0.75], atol=0.006)
    assert abs(obs["observation"][2] - 0.055) < 0.006
    successes = []
    for _ in range(10):  # scripted: move straight at the goal
        obs = env.reset()
        for _ in range(T):
            delta = obs["desired_goal"][:2] - obs["achieved_goal"][:2]
            obs, r, _, _, info = env.step(np.clip(delta / 0.02, -1, 1))
            assert info["is_success"] == r + 1.0
        successes.append(info["is_success"])
    env.close()
    assert np.mean(successes) == 1.0
    g = np.array([0.0, 0.6, 0.055])
    assert env.compute_reward(g + [0.0599, 0, 0], g) == 0.0
    assert env.compute_reward(g + [0.06, 0, 0], g) == -1.0


def _door_policy(env: Any, obs: dict[str, np.ndarray], start: np.ndarray) -> np.ndarray:
    """Keep the hand behind the handle on its arc and pull it, slowing down near the goal."""
    angle, goal = obs["achieved_goal"][0], obs["desired_goal"][0]
    if angle >= goal - 0.004:
        return np.zeros(3)
    to = angle + min(0.12, 0.4 * (goal - angle))
    c, s = np.cos(to), np.sin(to)
    r = start[:2] - env.hinge[:2]
    xy = env.hinge[:2] + np.array([c * r[0] + s * r[1], -s * r[0] + c * r[1]])
    return np.clip((np.append(xy, start[2]) - obs["observation"][:3]) / 0.02, -1, 1)


def test_sawyer_door_is_the_authors_angle_task() -> None:
    env: Any = make_env("SawyerDoor", seed=0)
    assert (env.observation_dim, env.goal_dim, env.action_dim, env.max_u) == (4, 1, 3, 1.0)
    goals = np.stack([env.reset()["desired_goal"] for _ in range(200)])[:, 0]
    assert goals.min() >= 0.0 and goals.max() <= 1.0472 and np.ptp(goals) > 0.9
    obs = env.reset()
    np.testing.assert_allclose(obs["observation"][:3], [0.19, 0.72, 0.15], atol=0.006)
    assert abs(obs["achieved_goal"][0]) < 0.002  # door closed
    np.testing.assert_array_equal(obs["observation"][3:], obs["achieved_goal"])
    for _ in range(20):  # pull straight back: the hook-like hand opens the door
        obs, *_ = env.step(np.array([0.0, -1.0, 0.0]))
    assert obs["achieved_goal"][0] > 0.3
    for _ in range(20):  # the hand stays in its box
        obs, *_ = env.step(np.array([-5.0, -5.0, 5.0]))
    np.testing.assert_allclose(obs["observation"][:3], [-0.12, 0.40, 0.20], atol=0.008)
    successes = []
    for _ in range(20):
        obs = env.reset()
        start = obs["observation"][:3].copy()
        for _ in range(T):
            obs, r, _, _, info = env.step(_door_policy(env, obs, start))
            assert info["is_success"] == r + 1.0
        successes.append(info["is_success"])
    env.close()
    assert np.mean(successes) >= 0.8
    assert env.compute_reward(np.array([0.519]), np.array([0.5])) == 0.0
    assert env.compute_reward(np.array([0.52]), np.array([0.5])) == -1.0


def test_meta_world_reach_keeps_its_own_id() -> None:
    env: Any = make_env("reach-v3", seed=0)
    first = env.reset()
    mw = env._env
    np.testing.assert_array_equal(first["desired_goal"], mw._target_pos)
    assert not np.array_equal(env.reset()["desired_goal"], first["desired_goal"])  # resampled
    obs, got = env.reset(), []
    for _ in range(T):
        action = np.zeros(4)
        action[:3] = np.clip(100.0 * (obs["desired_goal"] - obs["achieved_goal"]), -1, 1)
        obs, r, _, _, info = env.step(action)
        np.testing.assert_array_equal(obs["achieved_goal"], mw.tcp_center)
        assert info["is_success"] == info["success"] == r + 1.0
        got.append(info["success"])
    env.close()
    assert got[-1] == 1.0  # Meta-World's own success fired


def test_meta_world_door_keeps_its_own_id() -> None:
    env: Any = make_env("door-open-v3", seed=0)
    obs, rng = env.reset(), np.random.default_rng(0)
    np.testing.assert_array_equal(obs["desired_goal"], env._env._target_pos[:1])
    for angle in (0.0, -0.5, -1.0, -1.3, -1.5, -1.6):  # open the door by hand
        env._env._set_obj_xyz(np.array(angle))
        obs, r, _, _, info = env.step(rng.uniform(-0.1, 0.1, 4))
        assert info["is_success"] == info["success"] == r + 1.0
        assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"]) == r
    assert info["success"] == 1.0
    env.close()


@pytest.mark.parametrize("rollout", ["HandManipulatePenRotate"], indirect=True)
def test_pen_rotation_goal(rollout: Rollout) -> None:
    """Rotation goals (z ignored, 0.1 rad): batched reward equals the library's single-goal one."""
    env: Any = rollout.env
    own = env._env.unwrapped.compute_reward  # gymnasium-robotics, correct on single goals
    g = rollout.g()
    rng = np.random.default_rng(3)
    pairs = []
    for goal in g[:10]:
        for angle in (0.02, 0.3, 1.5):
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            delta = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])
            w0, v0, w1, v1 = goal[3], goal[4:], delta[0], delta[1:]
            quat = np.concatenate([[w0 * w1 - v0 @ v1], w0 * v1 + w1 * v0 + np.cross(v0, v1)])
            pairs.append((np.concatenate([goal[:3], quat]), goal, angle))
    a, b = np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
    expected = np.array([own(x, y, {}) for x, y in zip(a, b, strict=True)], np.float32)
    np.testing.assert_array_equal(env.compute_reward(a, b), expected)
    small = np.array([p[2] == 0.02 for p in pairs])
    assert np.all(expected[small] == 0.0) and np.any(expected[~small] == -1.0)
    # a rotation about the euler z axis only is ignored: success (the library's own batched
    # compute_reward gets this wrong, it overwrites batch row 2 instead of the z angle)
    from gymnasium_robotics.utils import rotations

    euler = rotations.quat2euler(g[:, 3:])
    euler[:, 2] += 1.0
    z_only = np.concatenate([g[:, :3], rotations.euler2quat(euler)], axis=1)
    assert all(own(x, y, {}) == 0.0 for x, y in zip(z_only, g, strict=True))
    np.testing.assert_array_equal(env.compute_reward(z_only, g), np.zeros(T, np.float32))
    grid = env.compute_reward(z_only.reshape(5, 10, 7), g.reshape(5, 10, 7))
    np.testing.assert_array_equal(grid, np.zeros((5, 10), np.float32))


def test_pen_rotation_is_made_whatever_its_first_goal() -> None:
    """gymnasium-robotics' sparse reward says about 8% of pen goals are not reached by
    themselves (its Euler round trip flips the quaternion's sign). The reward-convention probe
    must not take such a goal for a dense reward: seed 19's first goal is one (a her run died
    on it at start)."""
    env = make_env("HandManipulatePenRotate", seed=19)
    g = env.reset()["desired_goal"]
    assert float(env.compute_reward(g, g)) == -1.0  # the library's own verdict, kept
    assert float(env.compute_reward(-g, -g)) == 0.0  # the same rotation, the other sign
    env.close()


def test_terminated_env_keeps_T_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    env = make_env("PointMaze_UMaze-v3", seed=0)
    assert isinstance(env, GymGoalEnv)
    inner_step, calls = env._env.step, []

    def step(action: np.ndarray) -> Any:
        calls.append(1)
        o, r, _, tr, info = inner_step(action)
        return o, r, len(calls) == 3, tr, info

    monkeypatch.setattr(env._env, "step", step)
    env.reset()
    steps = [env.step(np.zeros(2)) for _ in range(T)]
    assert len(calls) == 3 and len(steps) == T
    assert [s[2] for s in steps] == [False, False] + [True] * (T - 2)
    assert [s[3] for s in steps] == [False] * (T - 1) + [True]
    for s in steps[3:]:
        np.testing.assert_array_equal(s[0]["observation"], steps[2][0]["observation"])
        assert s[4]["is_success"] == steps[2][4]["is_success"] and s[1] == steps[2][1]
    env.close()


def test_learner_dimensions_need_no_simulator() -> None:
    """A registry entry's spec is read without importing a simulator; an unlisted gymnasium id
    is built once for it; an unknown name fails as make_env does."""
    import subprocess
    import sys

    code = ("import sys; from bher.common.envs.registry import spec_for; "
            "s = spec_for('HandReach'); print(s.obs_dim, 'mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["63", "False"]
    assert spec_for("FetchPush-v4").goal_dim == 3
    with pytest.raises(UnknownEnvironmentError, match="FetchReach"):
        spec_for("NoSuchEnv-v0")


@pytest.mark.parametrize("env_id", ["FetchReach-v4", "HandReach-v3", "FetchPush-v4",
                                    "HandManipulatePenRotate-v1"])
def test_indexed_robot_lookups_give_the_library_observations(env_id: str) -> None:
    """bher's envs answer robot_get_obs from addresses found once; the same seeds and actions
    must give the library's own observations, rewards and success to the bit."""
    import gymnasium as gym

    from bher.common.envs.gym_goal import register_robotics
    from bher.common.envs.indexed_utils import IndexedMujocoUtils

    register_robotics()
    library = gym.make(env_id, max_episode_steps=50, disable_env_checker=True)
    library.reset(seed=5)  # as GymGoalEnv's constructor does: the solver warm-starts from it
    ours = GymGoalEnv(env_id, seed=5)
    assert isinstance(ours._env.unwrapped._utils, IndexedMujocoUtils)
    assert not isinstance(library.unwrapped._utils, IndexedMujocoUtils)
    mine = ours._env
    rng = np.random.default_rng(1)
    for episode in range(2):
        a, _ = library.reset(seed=5 + episode)
        b, _ = mine.reset(seed=5 + episode)
        for t in range(50):
            for k in a:
                assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), (episode, t, k)
            u = rng.uniform(-1, 1, library.action_space.shape).astype(np.float32)
            a, ra, _, _, ia = library.step(u)
            b, rb, _, _, ib = mine.step(u)
            assert ra == rb and ia["is_success"] == ib["is_success"]
    library.close()
    ours.close()


def test_indexed_robot_lookups_fall_back_where_a_joint_has_several_dofs() -> None:
    """A robot joint with more than one degree of freedom, or an unknown name, takes the
    library's own path."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    from bher.common.envs.indexed_utils import IndexedMujocoUtils

    xml = """<mujoco><worldbody>
      <body name="a"><joint name="robot0:hinge" type="hinge"/><geom size=".1"/></body>
      <body name="b" pos="1 0 0"><joint name="robot0:ball" type="ball"/><geom size=".1"/>
      </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[:] = np.arange(model.nq) + 1.0
    utils = IndexedMujocoUtils(mujoco_utils, model)
    names = ("robot0:hinge",)
    assert np.array_equal(utils.robot_get_obs(model, data, names)[0],
                          mujoco_utils.robot_get_obs(model, data, names)[0])
    assert utils._robot[names] is not None
    utils.set_joint_qpos(model, data, "robot0:hinge", 0.25)
    assert data.qpos[0] == 0.25 and utils._qpos["robot0:hinge"] == slice(0, 1)
    quat = np.array([0.0, 1.0, 0.0, 0.0])
    utils.set_joint_qpos(model, data, "robot0:ball", quat)  # the library's own path
    assert np.array_equal(data.qpos[1:5], quat) and utils._qpos["robot0:ball"] is None
    with pytest.raises(AssertionError, match="not part of the model"):
        utils.set_joint_qpos(model, data, "no_such_joint", 0.0)
    both = ("robot0:hinge", "robot0:ball")
    with pytest.raises(ValueError):  # the library's own ragged stack, reached unchanged
        mujoco_utils.robot_get_obs(model, data, both)
    with pytest.raises(ValueError):
        utils.robot_get_obs(model, data, both)
    assert utils._robot[both] is None
    import copy

    assert copy.copy(utils).robot_get_obs(model, data, names)[0] == data.qpos[0]
    bare = IndexedMujocoUtils.__new__(IndexedMujocoUtils)  # as copy and pickle first make it
    assert not hasattr(bare, "get_site_xpos")  # an AttributeError, not a RecursionError
    assert copy.copy(utils).get_site_xpos is mujoco_utils.get_site_xpos
