"""Goal-conditioned environments behind one small interface (`GoalEnv`).

Every environment returns dict observations with `observation`, `achieved_goal` and
`desired_goal` (1-D float arrays), has a fixed episode length T = `max_episode_steps`
(default 50; step T reports truncated=True, terminated is False unless the wrapped env ended),
puts `is_success` (0.0/1.0) in every step's info, and has a vectorized sparse
`compute_reward(ag, g)` ([..., goal_dim] -> [...] float32, 0 on success, -1 otherwise) that
agrees with `is_success`. Actions live in [-max_u, max_u]^action_dim.

Sources: Point2DLargeEnv is re-implemented here in numpy (multiworld's rules); Reacher wraps
gymnasium's MuJoCo Reacher-v5 with the BHER authors' goal wrapper; SawyerReach is the authors'
SawyerReachXYEnv-v1 and SawyerDoor their SawyerDoorAngle-v1 (multiworld), rebuilt on Meta-World's
Sawyer scenes; Meta-World's own
reach-v3 / door-open-v3 keep their own ids; FetchReach, HandReach, HandManipulatePenRotate and
any other registered gymnasium goal env (e.g. FetchPush-v4, PointMaze_UMaze-v3) go through
`GymGoalEnv`.
All MuJoCo envs are made without a render mode (headless).

Arrays returned by reset/step are fresh copies (never views of the env's internal state).
"""

from __future__ import annotations

import contextlib
import io
from functools import cache, partial
from typing import Any, Protocol, cast, runtime_checkable

import gymnasium as gym
import numpy as np

from bher.common.types import EnvSpec

Obs = dict[str, np.ndarray]
StepResult = tuple[Obs, float, bool, bool, dict[str, Any]]

DEFAULT_T = 50
PAPER_ENVS: tuple[str, ...] = ("Point2DLargeEnv", "Reacher", "FetchReach", "SawyerReach",
                               "SawyerDoor", "HandReach", "HandManipulatePenRotate")
# paper env -> the gymnasium id it is made from (used through GymGoalEnv)
_GYM_IDS = {"FetchReach": "FetchReach-v4", "HandReach": "HandReach-v3",
            "HandManipulatePenRotate": "HandManipulatePenRotate-v1"}
_ALIASES: dict[str, str] = {
    "Point2DLargeEnv-v1": "Point2DLargeEnv", "Reacher-v5": "Reacher",
    "SawyerReachXYEnv-v1": "SawyerReach", "SawyerDoorAngle-v1": "SawyerDoor",
    **{env_id: name for name, env_id in _GYM_IDS.items()},
}


@runtime_checkable
class GoalEnv(Protocol):
    """What the rest of the library assumes of an environment (and nothing else)."""

    name: str
    observation_dim: int
    goal_dim: int
    action_dim: int
    max_u: float
    max_episode_steps: int

    def reset(self, seed: int | None = None) -> Obs: ...
    def step(self, action: np.ndarray) -> StepResult: ...
    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray: ...
    def close(self) -> None: ...


class UnknownEnvironmentError(ValueError):
    """Neither a paper environment name nor a registered gymnasium id."""


def canonical_name(name: str) -> str:
    """The paper's name for an alias ("FetchReach-v4" -> "FetchReach"); other ids unchanged."""
    return _ALIASES.get(name, name)


def _sparse_reward(
    achieved_goal: np.ndarray, desired_goal: np.ndarray, threshold: float, inclusive: bool
) -> np.ndarray:
    """0 where ||ag - g|| < threshold (<= if inclusive), else -1; over the last axis."""
    d = np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)
    fail = d > threshold if inclusive else d >= threshold
    return -np.asarray(fail, dtype=np.float32)


def _action_bound(space: gym.Space[Any], name: str) -> tuple[int, float]:
    """(action_dim, max_u) of a symmetric 1-D Box [-max_u, max_u]^dim; ValueError otherwise."""
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise ValueError(f"{name}: action space must be a 1-D Box, got {space}")
    high, low = space.high, space.low
    if not (np.all(np.isfinite(high)) and np.all(low == -high) and np.all(high == high[0])):
        raise ValueError(f"{name}: action space must be a symmetric box [-m, m]^d, got {space}")
    return int(space.shape[0]), float(high[0])


def _pop_seed(env: Any, seed: int | None) -> int | None:
    """The reset's seed, else the one given at construction (used once), else None."""
    pending, env._pending_seed = env._pending_seed, None
    return pending if seed is None else seed


class Point2DLargeEnv:
    """multiworld's Point2DLargeEnv in numpy: a point in the arena [-4, 4]^2.

    Reset samples position and goal uniformly in the arena; a step clips the action to
    [-1, 1]^2, adds it to the position and clips the position to the arena. Observation and
    achieved goal are the position, desired goal the goal; success is distance < 1.
    """

    name = "Point2DLargeEnv"
    observation_dim = 2
    goal_dim = 2
    action_dim = 2
    max_u = 1.0
    BOUNDARY = 4.0
    TARGET_RADIUS = 1.0

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._rng = np.random.default_rng(seed)
        self._pos = np.zeros(2)
        self._goal = np.zeros(2)
        self._t = 0

    def reset(self, seed: int | None = None) -> Obs:
        seed = _pop_seed(self, seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._pos = self._rng.uniform(-self.BOUNDARY, self.BOUNDARY, size=2)
        self._goal = self._rng.uniform(-self.BOUNDARY, self.BOUNDARY, size=2)
        self._t = 0
        return self._obs()

    def _obs(self) -> Obs:
        return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(),
                "desired_goal": self._goal.copy()}

    def step(self, action: np.ndarray) -> StepResult:
        u = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._pos = np.clip(self._pos + u, -self.BOUNDARY, self.BOUNDARY)
        self._t += 1
        reward = float(self.compute_reward(self._pos, self._goal))
        truncated = self._t >= self.max_episode_steps
        return self._obs(), reward, False, truncated, {"is_success": reward + 1.0}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return _sparse_reward(achieved_goal, desired_goal, self.TARGET_RADIUS, inclusive=False)

    def close(self) -> None:
        pass


class ReacherGoalEnv:
    """gymnasium MuJoCo Reacher-v5 as a goal env.

    The BHER authors' goal wrapper: achieved_goal = fingertip xy, desired_goal = target xy (body
    positions, as Reacher's own distance reward uses them); the 8-d observation is cos/sin of
    the two joint angles and the two joint velocities (`raw[[0, 1, 2, 3, 6, 7]]`, Reacher's
    observation without the target and fingertip-minus-target, so the goal is not leaked) plus
    the fingertip xy. Success: distance <= 0.02 (reward -1 only where distance > 0.02).
    """

    name = "Reacher"
    goal_dim = 2
    observation_dim = 8
    THRESHOLD = 0.02
    _OBS_INDEX = np.array([0, 1, 2, 3, 6, 7])

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._env = gym.make("Reacher-v5", max_episode_steps=max_episode_steps,
                             disable_env_checker=True)
        self._mj: Any = self._env.unwrapped
        self.action_dim, self.max_u = _action_bound(self._env.action_space, self.name)
        self._goal = np.zeros(2)
        self._t = 0

    def _obs(self, raw: np.ndarray) -> Obs:
        tip = self._mj.get_body_com("fingertip")[:2].copy()
        return {"observation": np.concatenate([raw[self._OBS_INDEX], tip]),
                "achieved_goal": tip, "desired_goal": self._goal.copy()}

    def reset(self, seed: int | None = None) -> Obs:
        raw, _ = self._env.reset(seed=_pop_seed(self, seed))
        self._goal = self._mj.get_body_com("target")[:2].copy()
        self._t = 0
        return self._obs(raw)

    def step(self, action: np.ndarray) -> StepResult:
        raw, _, terminated, _, _ = self._env.step(action)
        self._t += 1
        obs = self._obs(raw)
        reward = float(self.compute_reward(obs["achieved_goal"], self._goal))
        truncated = self._t >= self.max_episode_steps
        return obs, reward, bool(terminated), truncated, {"is_success": reward + 1.0}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return _sparse_reward(achieved_goal, desired_goal, self.THRESHOLD, inclusive=True)

    def close(self) -> None:
        self._env.close()


class _SawyerGoalEnv:
    """Shared plumbing of the Meta-World (v3) adapters; subclasses pick the goal.

    The raw Meta-World env is made without a render mode and with `_set_task_called = True`,
    `_freeze_rand_vec = False` and `seeded_rand_vec = True`: every reset then draws a fresh
    task vector (object and goal positions) from the env's own `np_random` (seeded by
    `env.seed`). That is how MT1's `_make_tasks` generates its tasks, minus the freezing to
    a list of 50 pre-drawn tasks, so every episode gets a new goal. `_partially_observable`
    stays True (the last 3 goal slots of the 39-d observation are zero) and the observation
    is the first 36 entries: hand xyz, gripper opening, padded object pos/quat, and the same
    18 values of the previous frame. Meta-World's `max_path_length` is set to T, so a step
    past T without a reset raises Meta-World's ValueError.
    """

    name: str
    goal_dim: int
    _TASK: str
    observation_dim = 36

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        env: Any = ALL_V3_ENVIRONMENTS[self._TASK]()
        env._partially_observable = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env._set_task_called = True
        env.max_path_length = max_episode_steps
        self._env = env
        self.action_dim, self.max_u = _action_bound(env.action_space, self.name)
        self._goal = np.zeros(self.goal_dim)
        self._t = 0

    def _achieved(self, raw: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _desired(self) -> np.ndarray:
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> Obs:
        seed = _pop_seed(self, seed)
        if seed is not None:
            self._env.seed(seed)
        raw, _ = self._env.reset()
        self._goal = self._desired()
        self._t = 0
        return {"observation": raw[:36], "achieved_goal": self._achieved(raw),
                "desired_goal": self._goal.copy()}

    def step(self, action: np.ndarray) -> StepResult:
        raw, _, _, _, info = self._env.step(action)
        self._t += 1
        ag = self._achieved(raw)
        reward = float(self.compute_reward(ag, self._goal))
        info["is_success"] = reward + 1.0
        obs = {"observation": raw[:36], "achieved_goal": ag, "desired_goal": self._goal.copy()}
        return obs, reward, False, self._t >= self.max_episode_steps, info

    def close(self) -> None:
        self._env.close()


class _MocapSawyer:
    """The BHER authors' multiworld Sawyer tasks rebuilt on a Meta-World scene (its arm, mocap
    weld and table), driven here through MuJoCo directly.

    A step clips the action to [-1, 1], moves the mocap by ACTION_SCALE m per unit along the
    controlled axes, clips it to the hand box [HAND_LOW, HAND_HIGH], keeps the gripper closed and
    runs SUBSTEPS simulator steps (0.125 s) so the hand follows the mocap. Reset drives the hand
    to its start through RESET_PATH (the settled state is computed once and restored after
    that: the scene has no randomness), then draws a goal.
    """

    name: str
    observation_dim: int
    goal_dim: int
    action_dim: int
    max_u = 1.0
    THRESHOLD: float
    _SCENE: str
    HAND_LOW: np.ndarray
    HAND_HIGH: np.ndarray
    RESET_PATH: tuple[tuple[float, float, float], ...]
    ACTION_SCALE = 0.02
    SUBSTEPS = 50

    def __init__(self, seed: int | None = None, max_episode_steps: int = DEFAULT_T) -> None:
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self._mujoco = mujoco
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        self._rng = np.random.default_rng(seed)
        self._source: Any = ALL_V3_ENVIRONMENTS[self._SCENE]()  # owns the model and data
        self._model, self._data = self._source.model, self._source.data
        self._hand = self._model.body("hand").id
        self._prepare_scene()
        self._start: tuple[np.ndarray, ...] | None = None
        self._goal = np.zeros(self.goal_dim)
        self._t = 0

    def _prepare_scene(self) -> None:
        """Edit the model and the initial state once (subclasses)."""

    def _settle(self, substeps: int) -> None:
        d = self._data
        d.mocap_quat[0] = (1.0, 0.0, 1.0, 0.0)
        d.ctrl[:] = (1.0, -1.0)  # gripper closed
        self._mujoco.mj_step(self._model, d, nstep=substeps)

    def _reset_state(self) -> None:
        m, d = self._model, self._data
        if self._start is None:
            self._mujoco.mj_resetData(m, d)
            self._initial_state()
            for point in self.RESET_PATH:
                d.mocap_pos[0] = point
                self._settle(10 * self.SUBSTEPS)
            self._start = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.mocap_pos.copy(),
                           d.mocap_quat.copy(), d.ctrl.copy())
        # every reset, the first included, restores the same state: same seed, same numbers
        self._mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:], d.act[:], d.mocap_pos[:], d.mocap_quat[:], d.ctrl[:] = (
            a.copy() for a in self._start)
        self._mujoco.mj_forward(m, d)

    def _initial_state(self) -> None:
        """Set qpos before the hand is driven to its start (subclasses)."""

    def hand(self) -> np.ndarray:
        return self._data.xpos[self._hand].copy()

    def _sample_goal(self) -> np.ndarray:
        raise NotImplementedError

    def _obs(self) -> Obs:
        raise NotImplementedError

    def _move(self, a: np.ndarray) -> np.ndarray:
        """The mocap target after action a (clipped to [-1, 1])."""
        raise NotImplementedError

    def reset(self, seed: int | None = None) -> Obs:
        seed = _pop_seed(self, seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._reset_state()
        self._goal = self._sample_goal()
        self._t = 0
        return self._obs()

    def step(self, action: np.ndarray) -> StepResult:
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self._data.mocap_pos[0] = np.clip(self._move(a), self.HAND_LOW, self.HAND_HIGH)
        self._settle(self.SUBSTEPS)
        self._t += 1
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], self._goal))
        truncated = self._t >= self.max_episode_steps
        return obs, reward, False, truncated, {"is_success": reward + 1.0}

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def close(self) -> None:
        self._source.close()


class SawyerReachXYGoalEnv(_MocapSawyer):
    """The BHER authors' SawyerReach (multiworld's SawyerReachXYEnv-v1) on Meta-World's Sawyer.

    Meta-World's reach-v3 scene; its puck is taken out (no gravity, no contacts, parked away
    from the arm). The 2-d action moves the mocap by 0.02 m per unit in x and y with z held at
    0.055, inside the hand box (-0.2, 0.55, 0.05)-(0.2, 0.75, 0.3). Reset puts the hand at
    (0, 0.55, 0.055), the point of the box nearest multiworld's reset position. Goals are
    uniform over x in [-0.2, 0.2], y in [0.55, 0.75], z = 0.055. Observation and achieved goal
    = the hand body's position; success: distance < 0.06 (multiworld's indicator threshold,
    Euclidean as in the -v1 registration).
    """

    name = "SawyerReach"
    observation_dim = 3
    goal_dim = 3
    action_dim = 2
    THRESHOLD = 0.06
    _SCENE = "reach-v3"
    HAND_LOW = np.array([-0.2, 0.55, 0.05])
    HAND_HIGH = np.array([0.2, 0.75, 0.3])
    Z = 0.055
    RESET_PATH = ((0.0, 0.55, 0.055),)

    def _prepare_scene(self) -> None:
        m = self._model
        puck = m.body("obj").id
        m.body_gravcomp[puck] = 1.0
        for geom in np.flatnonzero(m.geom_bodyid == puck):
            m.geom_contype[geom] = m.geom_conaffinity[geom] = 0
        self._puck_qpos = int(m.jnt_qposadr[m.joint("objjoint").id])

    def _initial_state(self) -> None:
        self._data.qpos[self._puck_qpos:self._puck_qpos + 3] = (0.0, 1.5, -0.5)

    def _sample_goal(self) -> np.ndarray:
        low, high = self.HAND_LOW.copy(), self.HAND_HIGH.copy()
        low[2] = high[2] = self.Z
        return self._rng.uniform(low, high)

    def _obs(self) -> Obs:
        hand = self.hand()
        return {"observation": hand, "achieved_goal": hand.copy(),
                "desired_goal": self._goal.copy()}

    def _move(self, a: np.ndarray) -> np.ndarray:
        pos = self._data.mocap_pos[0].copy()
        pos[:2] += a * self.ACTION_SCALE
        pos[2] = self.Z
        return pos

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return _sparse_reward(achieved_goal, desired_goal, self.THRESHOLD, inclusive=False)


class SawyerDoorAngleGoalEnv(_MocapSawyer):
    """The BHER authors' SawyerDoor (multiworld's SawyerDoorAngle-v1) on Meta-World's door.

    No pull-hook model ships with Meta-World, so the scene is door-open-v3's door with its
    hinge angle as the goal: the door body fixed at (0, 0.9, 0.15) (the task's nominal
    position), closed at reset; the hand starts behind the handle at handle height,
    (0.19, 0.72, 0.15), where pulling it back opens the door, as the authors' hook starts at
    the handle. The 3-d action moves the mocap by 0.02 m per unit inside the box
    (-0.12, 0.40, 0.12)-(0.22, 0.73, 0.20): wide enough for the handle's arc from 0 to 60
    degrees (this door's handle swings on a 0.39 m radius, so the authors' 0.1 x 0.2 m box
    cannot hold it). Observation = hand xyz + door angle (4-d); achieved goal = the door angle
    (rad, 0 closed, opening positive); goal uniform in [0, 1.0472]; success: |angle - goal|
    < 0.02 rad.
    """

    name = "SawyerDoor"
    observation_dim = 4
    goal_dim = 1
    action_dim = 3
    THRESHOLD = 0.02
    MAX_ANGLE = 1.0472
    _SCENE = "door-open-v3"
    DOOR_POS = (0.0, 0.9, 0.15)
    HAND_LOW = np.array([-0.12, 0.40, 0.12])
    HAND_HIGH = np.array([0.22, 0.73, 0.20])
    RESET_PATH = ((0.0, 0.6, 0.25), (0.19, 0.72, 0.25), (0.19, 0.72, 0.15))

    def _prepare_scene(self) -> None:
        m = self._model
        m.body("door").pos = self.DOOR_POS
        self._door_qpos = int(m.jnt_qposadr[m.joint("doorjoint").id])
        self.hinge = self._source.data.xpos[m.body("door_link").id].copy()  # updated at reset

    def angle(self) -> float:
        return float(-self._data.qpos[self._door_qpos])

    def _reset_state(self) -> None:
        super()._reset_state()
        self.hinge = self._data.xpos[self._model.body("door_link").id].copy()

    def _sample_goal(self) -> np.ndarray:
        return self._rng.uniform(0.0, self.MAX_ANGLE, size=1)

    def _obs(self) -> Obs:
        angle = np.array([self.angle()])
        return {"observation": np.concatenate([self.hand(), angle]), "achieved_goal": angle,
                "desired_goal": self._goal.copy()}

    def _move(self, a: np.ndarray) -> np.ndarray:
        return self._data.mocap_pos[0] + a * self.ACTION_SCALE

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        diff = np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal))[..., 0]
        return -np.asarray(diff >= self.THRESHOLD, dtype=np.float32)


class MetaWorldReachGoalEnv(_SawyerGoalEnv):
    """Meta-World reach-v3 (its own id, not the paper's SawyerReach): move the gripper's
    tool-centre point to a random 3-D target.

    achieved_goal = `env.tcp_center` (mean of the rightEndEffector / leftEndEffector sites),
    desired_goal = `env._target_pos` (hidden from the observation). Success: distance <= 0.05,
    exactly Meta-World's `evaluate_state` (`reach_dist <= 0.05`).
    """

    name = "reach-v3"
    goal_dim = 3
    _TASK = "reach-v3"
    THRESHOLD = 0.05

    def _achieved(self, raw: np.ndarray) -> np.ndarray:
        return np.array(self._env.tcp_center, dtype=np.float64)

    def _desired(self) -> np.ndarray:
        return np.array(self._env._target_pos, dtype=np.float64)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        return _sparse_reward(achieved_goal, desired_goal, self.THRESHOLD, inclusive=True)


class MetaWorldDoorGoalEnv(_SawyerGoalEnv):
    """Meta-World door-open-v3 (its own id, not the paper's SawyerDoor): pull the door open
    until the handle reaches the target x.

    The goal is 1-D: achieved_goal = the x coordinate of the door handle (`obs[4]`, the
    `handle` geom's xpos), desired_goal = `env._target_pos[0]`, where `_target_pos =
    door position + (-0.3, -0.45, 0)` and the door position is resampled every reset.
    Meta-World's success test is exactly `abs(obs[4] - _target_pos[0]) <= 0.08` (y and z of
    the target are not used), so compute_reward(ag, g) == 0 iff info["success"] == 1.
    """

    name = "door-open-v3"
    goal_dim = 1
    _TASK = "door-open-v3"
    THRESHOLD = 0.08

    def _achieved(self, raw: np.ndarray) -> np.ndarray:
        return raw[4:5].copy()

    def _desired(self) -> np.ndarray:
        return np.array(self._env._target_pos[:1], dtype=np.float64)

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        diff = np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal))[..., 0]
        return -np.asarray(diff > self.THRESHOLD, dtype=np.float32)


def _hand_manipulate_reward(env: Any, ag: np.ndarray, g: np.ndarray, info: Any) -> np.ndarray:
    """gymnasium-robotics' sparse HandManipulate reward, correctly vectorized.

    The library's own `_goal_distance` is only right for single goals when
    `ignore_z_target_rotation` is set (it writes `euler_a[2]`, i.e. batch row 2, and its
    `quat_mul` rejects inputs with more than 2 dims); this is the same formula over [..., 7].
    """
    from gymnasium_robotics.utils import rotations

    ag, g = np.asarray(ag, dtype=np.float64), np.asarray(g, dtype=np.float64)
    ok = np.ones(ag.shape[:-1], dtype=bool)
    if env.target_position != "ignore":
        ok &= np.linalg.norm(ag[..., :3] - g[..., :3], axis=-1) < env.distance_threshold
    if env.target_rotation != "ignore":
        qa, qb = ag[..., 3:], g[..., 3:]
        if env.ignore_z_target_rotation:
            euler_a = rotations.quat2euler(qa)
            euler_a[..., 2] = rotations.quat2euler(qb)[..., 2]
            qa = rotations.euler2quat(euler_a)
        # real part of qa * conj(qb), summed in the library's order
        w = qa[..., 0] * qb[..., 0] + qa[..., 1] * qb[..., 1]
        w = w + qa[..., 2] * qb[..., 2] + qa[..., 3] * qb[..., 3]
        ok &= 2 * np.arccos(np.clip(w, -1.0, 1.0)) < env.rotation_threshold
    return ok.astype(np.float32) - np.float32(1.0)


class GymGoalEnv:
    """Any registered gymnasium goal env (Dict observation + unwrapped.compute_reward).

    Used for FetchReach-v4 (gripper xyz, 0.05 m), HandReach-v3 (5 fingertip xyz, 0.01 m),
    HandManipulatePenRotate-v1 (pen pose, rotation within 0.1 rad ignoring z, position
    ignored) with the envs' own goals, thresholds and compute_reward (for sparse
    HandManipulate envs `_hand_manipulate_reward`, the same formula correctly vectorized),
    and for any other id, e.g. FetchPush-v4 or PointMaze_UMaze-v3.

    The reward convention is probed once at construction (compute_reward(g, g) versus
    far-away / perturbed goals): 0/-1 is kept, 1/0 (PointMaze) is shifted by -1, anything
    else (dense rewards) raises ValueError. is_success is info["is_success"], else
    info["success"], else reward == 0. The env is made with max_episode_steps=T. If it
    terminates before T, the remaining steps repeat the last observation, reward and info
    (is_success unchanged) with terminated=True, so an episode always has exactly T steps.
    """

    def __init__(self, env_id: str, seed: int | None = None,
                 max_episode_steps: int = DEFAULT_T, name: str | None = None) -> None:
        self.name = name or env_id
        self.max_episode_steps = max_episode_steps
        self._pending_seed = seed
        try:
            env = gym.make(env_id, max_episode_steps=max_episode_steps, disable_env_checker=True)
        except Exception as exc:
            raise ValueError(f"cannot make gymnasium env {env_id!r}: {exc}") from exc
        space, u = env.observation_space, cast(Any, env.unwrapped)
        keys = ("observation", "achieved_goal", "desired_goal")
        why = None
        if not (isinstance(space, gym.spaces.Dict) and all(k in space.spaces for k in keys)):
            why = f"its observation space is not a Dict with keys {keys} (got {space})"
        elif not callable(getattr(u, "compute_reward", None)):
            why = "its unwrapped env has no compute_reward"
        if why is not None:
            env.close()
            raise ValueError(f"{env_id!r} is not a goal env: {why}")
        self._env = env
        self._compute = u.compute_reward
        if hasattr(u, "ignore_z_target_rotation") and getattr(u, "reward_type", "") == "sparse":
            self._compute = partial(_hand_manipulate_reward, u)
        self.observation_dim = int(np.prod(space["observation"].shape))
        self.goal_dim = int(np.prod(space["desired_goal"].shape))
        self.action_dim, self.max_u = _action_bound(env.action_space, self.name)
        obs, _ = env.reset(seed=seed)
        self._offset = self._probe_offset(obs)
        self._t = 0
        self._last: StepResult | None = None

    def _probe_offset(self, obs: Obs) -> float:
        g = np.asarray(obs["desired_goal"], dtype=np.float64)
        r_success = float(np.asarray(self._compute(g, g.copy(), {})))
        if r_success not in (0.0, 1.0):
            raise ValueError(f"{self.name}: compute_reward(g, g) = {r_success}, expected a sparse "
                             "0/-1 or 1/0 reward (dense rewards are not supported)")
        offset = -r_success
        ag = np.asarray(obs["achieved_goal"], dtype=np.float64)
        others = np.stack([g + 1e3, -g, ag, g + 10.0, g + 1.0, g + 0.1, g + 0.01])
        r = np.asarray(self._compute(others, np.broadcast_to(g, others.shape).copy(), {}))
        if not np.all((r + offset == 0.0) | (r + offset == -1.0)):
            raise ValueError(f"{self.name}: compute_reward is not a sparse 0/-1 or 1/0 reward "
                             f"(probe gave {r.tolist()}); dense rewards are not supported")
        return offset

    def reset(self, seed: int | None = None) -> Obs:
        obs, _ = self._env.reset(seed=_pop_seed(self, seed))
        self._t = 0
        self._last = None
        return obs

    def step(self, action: np.ndarray) -> StepResult:
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        if self._last is not None:  # the wrapped env terminated: absorbing last state
            obs, reward, _, _, info = self._last
            return {k: v.copy() for k, v in obs.items()}, reward, True, truncated, dict(info)
        obs, raw_reward, terminated, _, info = self._env.step(action)
        reward = float(raw_reward) + self._offset
        success = info.get("is_success", info.get("success"))
        info["is_success"] = float(reward == 0.0) if success is None else float(success)
        if terminated:
            self._last = (obs, reward, True, False, info)
        return obs, reward, bool(terminated), truncated, info

    def compute_reward(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        r = np.asarray(self._compute(achieved_goal, desired_goal, {}), dtype=np.float32)
        return r + np.float32(self._offset) if self._offset else r

    def close(self) -> None:
        self._env.close()


@cache
def _register_robotics() -> None:
    # Its import prints a notice about the Adroit envs (not used here) to stderr on every start.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)


def _unknown(name: str) -> UnknownEnvironmentError:
    return UnknownEnvironmentError(
        f"unknown environment {name!r}: known paper environments are {', '.join(PAPER_ENVS)} "
        "(aliases: " + ", ".join(_ALIASES) + "); any registered gymnasium goal-env id "
        "(Dict observation with observation/achieved_goal/desired_goal and compute_reward, "
        "e.g. FetchPush-v4, PointMaze_UMaze-v3) is accepted too"
    )


def make_env(name: str, seed: int | None = None, *,
             max_episode_steps: int = DEFAULT_T) -> GoalEnv:
    """Make a paper environment (or alias) or any registered gymnasium goal env.

    `seed` seeds the first reset that is called without a seed (so make_env(n, s).reset()
    equals make_env(n).reset(seed=s)); later resets continue the env's random stream.
    """
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    canon = canonical_name(name)
    own = {"Point2DLargeEnv": Point2DLargeEnv, "Reacher": ReacherGoalEnv,
           "SawyerReach": SawyerReachXYGoalEnv, "SawyerDoor": SawyerDoorAngleGoalEnv,
           "reach-v3": MetaWorldReachGoalEnv, "door-open-v3": MetaWorldDoorGoalEnv}.get(canon)
    if own is not None:
        return own(seed, max_episode_steps)
    _register_robotics()
    if canon in _GYM_IDS:
        return GymGoalEnv(_GYM_IDS[canon], seed, max_episode_steps, name=canon)
    if name not in gym.registry:
        raise _unknown(name)
    return GymGoalEnv(name, seed, max_episode_steps)


def env_spec(env: GoalEnv) -> EnvSpec:
    """The dimensions every process agrees on, from a built environment."""
    return EnvSpec(env.observation_dim, env.goal_dim, env.action_dim, env.max_u,
                   env.max_episode_steps)
