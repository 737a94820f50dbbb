"""The environments bher knows by name: one `EnvEntry` per environment, and `make_env`.

An entry says where the environment's class lives (imported only when one is made, so reading
the registry costs no simulator import), the gymnasium id it wraps if any, its aliases, its
dimensions and the layout of its goal vector (for HEREBP's trajectory energy): facts about the
environment only. How bher trains on it (its preset) is `bher.common.config.presets`.

Adding an environment: write its `GoalEnv` class in a module of this package (see `base.py` for
the interface), add one entry to `ENVS` and, for settings other than `DEFAULT_PRESET`'s, one to
`bher.common.config.presets.PRESETS`.

Names that are not in the registry go to gymnasium: any registered goal-env id (a Dict
observation with observation / achieved_goal / desired_goal and `compute_reward`), also in
gymnasium's `module:EnvId` form, which imports `module` first (as `gym.make` does). Packages
that register environments when imported can also be named in the configuration's
`env_packages`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from bher.common.envs.base import DEFAULT_T, GoalEnv, UnknownEnvironmentError, env_spec
from bher.common.types import EnvSpec


@dataclass(frozen=True)
class EnvEntry:
    name: str
    """The name bher uses (the paper's, where the paper has the environment)."""
    factory: str
    """`module:attribute` of the GoalEnv class, relative to bher.common.envs."""
    gym_id: str = ""
    """The gymnasium id the class wraps (GymGoalEnv's argument), if any."""
    aliases: tuple[str, ...] = ()
    """Other names accepted for it."""
    goal_layout: str = "vector"
    """planar, points3 (3-d points), pose7 (position + quaternion) or vector."""
    paper: bool = True
    """One of the paper's seven environments."""
    goal_cell: float = 0.005
    """The cell of the goal-coverage grid (Appendix D): a tenth of the task's success distance
    (at the success distance itself Reacher's whole reachable disk is 392 cells, which every
    variant covers within 3-6 epochs)."""
    dims: tuple[int, int, int, float] | None = None
    """(observation, goal, action dimensions, max_u): what the learner needs, known without a
    simulator (`spec_for`); tests check them against the built environment."""


ENVS: dict[str, EnvEntry] = {e.name: e for e in (
    EnvEntry("Point2DLargeEnv", "point2d:Point2DLargeEnv", dims=(2, 2, 2, 1.0),
             aliases=("Point2DLargeEnv-v1",), goal_layout="planar", goal_cell=0.1),
    EnvEntry("Reacher", "reacher:ReacherGoalEnv", dims=(8, 2, 2, 1.0), aliases=("Reacher-v5",),
             goal_layout="planar", goal_cell=0.002),
    EnvEntry("FetchReach", "gym_goal:GymGoalEnv", dims=(10, 3, 4, 1.0), gym_id="FetchReach-v4",
             aliases=("FetchReach-v4",), goal_layout="points3"),
    EnvEntry("SawyerReach", "sawyer:SawyerReachXYGoalEnv", dims=(3, 3, 2, 1.0),
             aliases=("SawyerReachXYEnv-v1",), goal_layout="points3", goal_cell=0.006),
    EnvEntry("SawyerDoor", "sawyer:SawyerDoorAngleGoalEnv", dims=(4, 1, 3, 1.0),
             aliases=("SawyerDoorAngle-v1",), goal_cell=0.002),
    EnvEntry("HandReach", "gym_goal:GymGoalEnv", dims=(63, 15, 20, 1.0), gym_id="HandReach-v3",
             aliases=("HandReach-v3",), goal_layout="points3", goal_cell=0.001),
    EnvEntry("HandManipulatePenRotate", "gym_goal:GymGoalEnv", dims=(61, 7, 20, 1.0),
             gym_id="HandManipulatePenRotate-v1", aliases=("HandManipulatePenRotate-v1",),
             goal_layout="pose7", goal_cell=0.01),
    EnvEntry("reach-v3", "sawyer:MetaWorldReachGoalEnv", dims=(36, 3, 4, 1.0),
             goal_layout="points3", paper=False),
    EnvEntry("door-open-v3", "sawyer:MetaWorldDoorGoalEnv", dims=(36, 1, 4, 1.0),
             goal_layout="points3", paper=False),
)}
PAPER_ENVS: tuple[str, ...] = tuple(n for n, e in ENVS.items() if e.paper)
_ALIASES: dict[str, str] = {a: e.name for e in ENVS.values() for a in e.aliases}


def canonical_name(name: str) -> str:
    """bher's name for an alias ("FetchReach-v4" -> "FetchReach"); other ids unchanged."""
    return _ALIASES.get(name, name)


def entry(name: str) -> EnvEntry | None:
    """The registry entry of a name or alias; None for gymnasium ids."""
    return ENVS.get(canonical_name(name))


def goal_layout(name: str, goal_dim: int) -> str:
    """The goal vector's layout: the entry's, else guessed from its size."""
    e = entry(name)
    if e is not None:
        return e.goal_layout
    if name.startswith("HandManipulate") and goal_dim == 7:
        return "pose7"
    if goal_dim == 2:
        return "planar"
    return "points3" if goal_dim % 3 == 0 else "vector"


def goal_cell(name: str) -> float:
    """The goal-coverage grid's cell for an environment: its entry's, else 0.005 (a tenth of
    gymnasium's robotics tasks' success distance)."""
    e = entry(name)
    return e.goal_cell if e is not None else 0.005


def import_packages(modules: str | list[str] | tuple[str, ...]) -> None:
    """Import packages that register gymnasium environments (rl-zoo's --gym-packages); a
    string is a comma-separated list."""
    if isinstance(modules, str):
        modules = [m.strip() for m in modules.split(",") if m.strip()]
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise UnknownEnvironmentError(
                f"cannot import env package {module!r}: {exc}") from None


SIMULATOR_IMPORTS = {
    "gym_goal": ("gymnasium_robotics",),
    "sawyer": ("mujoco", "metaworld.env_dict"),
}
"""What each env module imports when it builds its first environment."""


def simulator_imports(name: str, packages: str = "") -> list[str]:
    """The modules that make_env(name) will import, for a process that imports them ahead
    (bher run's fork server): the env's own module, its simulator's packages, `packages`."""
    listed = [m.strip() for m in packages.split(",") if m.strip()]
    e = entry(name)
    if e is None:
        return [*listed, "bher.common.envs.gym_goal", "gymnasium_robotics"]  # a gymnasium id
    module = e.factory.split(":", 1)[0]
    return [*listed, f"bher.common.envs.{module}", *SIMULATOR_IMPORTS.get(module, ())]


def _unknown(name: str) -> UnknownEnvironmentError:
    return UnknownEnvironmentError(
        f"unknown environment {name!r}: known are {', '.join(ENVS)} (aliases: "
        f"{', '.join(_ALIASES)}); any registered gymnasium goal-env id (Dict observation with "
        "observation/achieved_goal/desired_goal and compute_reward, e.g. FetchPush-v4, "
        "PointMaze_UMaze-v3) is accepted too, also as module:EnvId, or with the package that "
        "registers it in env_packages"
    )


def _load(factory: str) -> Any:
    module, _, attr = factory.partition(":")
    return getattr(importlib.import_module(f"bher.common.envs.{module}"), attr)


def spec_for(name: str, *, max_episode_steps: int = DEFAULT_T, packages: str = "") -> EnvSpec:
    """The environment's dimensions without a simulator where the registry knows them (every
    entry); any other id is built once, read and closed. Unknown names fail as in make_env."""
    import_packages(packages)
    e = entry(name)
    if e is not None and e.dims is not None:
        return EnvSpec(*e.dims, max_episode_steps)
    env = make_env(name, max_episode_steps=max_episode_steps, packages=packages)
    try:
        return env_spec(env)
    finally:
        env.close()


def make_env(name: str, seed: int | None = None, *, max_episode_steps: int = DEFAULT_T,
             packages: str = "") -> GoalEnv:
    """Make a registered environment (or alias) or any registered gymnasium goal env, after
    importing `packages` (comma-separated modules that register environments).

    `seed` seeds the first reset that is called without a seed (so make_env(n, s).reset()
    equals make_env(n).reset(seed=s)); later resets continue the env's random stream.
    """
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    import_packages(packages)
    e = entry(name)
    if e is not None:
        cls = _load(e.factory)
        if e.gym_id:
            cls = partial(cls, e.gym_id, name=e.name)
        return cls(seed, max_episode_steps)
    gym_goal = importlib.import_module("bher.common.envs.gym_goal")
    gym_goal.register_robotics()
    env_id = name
    if ":" in name:  # gymnasium's module:EnvId
        module, _, env_id = name.partition(":")
        import_packages([module])
    import gymnasium as gym

    if env_id not in gym.registry:
        raise _unknown(name)
    return gym_goal.GymGoalEnv(env_id, seed, max_episode_steps, name=name)


RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""compute_reward(achieved_goal, desired_goal) -> reward, over any leading dims."""


def reward_fn(name: str, *, packages: str = "") -> RewardFn:
    """The reward the replay relabels with: the compute_reward of an environment of its own,
    made here and used for nothing else (a pure function of the goals, so whichever process
    holds it and whatever that env's simulator does, the same numbers). The one way every
    runner finds it: `bher train` and `bher-replay` alike."""
    return make_env(name, packages=packages).compute_reward
