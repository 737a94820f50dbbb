"""gymnasium-robotics' MuJoCo helpers with the robot's joint lookups done once per model.

The library's `robot_get_obs` looks every robot joint up by name on every step, through two Python
calls per joint: on HandReach (24 robot joints) that costs more than the 20 physics substeps, on
FetchReach about a third of them. `IndexedMujocoUtils` stands in for the library's `mujoco_utils`
module on one env (`env.unwrapped._utils`, the only way the robotics envs reach it) and answers
`robot_get_obs` with one gather over addresses found once, and `set_joint_qpos` of a one-dof
joint (the Fetch envs hold the gripper's two fingers in place that way every step) with a
slice found once; every other helper is the library's.
Its values are the library's to the bit (tests/test_envs.py compares them step by step).
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import mujoco
import numpy as np

_ONE_DOF = (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)


class IndexedMujocoUtils:
    def __init__(self, utils: ModuleType, model: Any) -> None:
        self._utils = utils
        self._model = model
        # joint names -> (qpos addresses, qvel addresses) of the robot's joints, or None where
        # a joint has more than one degree of freedom (the library's code path then)
        self._robot: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray] | None] = {}
        self._qpos: dict[str, slice | None] = {}  # a one-dof joint's qpos slice, else None

    def __getattr__(self, name: str) -> Any:
        # only for the library's other helpers; never for this object's own state or
        # protocols (copy and pickle probe for __setstate__ before __init__ has run)
        utils = self.__dict__.get("_utils")
        if utils is None or name.startswith("__") or name in ("_model", "_robot", "_qpos"):
            raise AttributeError(name)
        return getattr(utils, name)

    def _one_dof(self, name: str) -> int | None:
        """Joint `name`'s id where the model has it with one degree of freedom, else None."""
        i = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_JOINT, name)
        return i if i >= 0 and self._model.jnt_type[i] in _ONE_DOF else None

    def _addresses(self, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray] | None:
        ids = [self._one_dof(n) for n in names if n.startswith("robot")]
        if None in ids:
            return None
        ids_a, model = np.asarray(ids, np.int64), self._model
        return model.jnt_qposadr[ids_a].astype(np.int64), model.jnt_dofadr[ids_a].astype(np.int64)

    def robot_get_obs(self, model: Any, data: Any, joint_names: Any) -> tuple[np.ndarray, ...]:
        if model is not self._model or data.qpos is None or not joint_names:
            return self._utils.robot_get_obs(model, data, joint_names)
        key = tuple(joint_names)
        if key not in self._robot:
            self._robot[key] = self._addresses(key)
        found = self._robot[key]
        if found is None:
            return self._utils.robot_get_obs(model, data, joint_names)
        # the library stacks one 1-element copy per joint into [n, 1] and squeezes it
        return np.squeeze(data.qpos[found[0]]), np.squeeze(data.qvel[found[1]])

    def set_joint_qpos(self, model: Any, data: Any, name: str, value: Any) -> None:
        if model is not self._model:
            return self._utils.set_joint_qpos(model, data, name, value)
        if name not in self._qpos:
            i = self._one_dof(name)
            start = None if i is None else int(model.jnt_qposadr[i])
            self._qpos[name] = None if start is None else slice(start, start + 1)
        where = self._qpos[name]
        if where is None:  # unknown names and multi-dof joints: the library's checks
            return self._utils.set_joint_qpos(model, data, name, value)
        data.qpos[where] = np.array(value)
        return None


def index_robot_lookups(unwrapped: Any) -> bool:
    """Give a gymnasium-robotics MuJoCo env indexed robot lookups; False (and nothing changed)
    for an env that does not use the library's mujoco_utils."""
    from gymnasium_robotics.utils import mujoco_utils

    if getattr(unwrapped, "_utils", None) is not mujoco_utils or not hasattr(unwrapped, "model"):
        return False
    unwrapped._utils = IndexedMujocoUtils(mujoco_utils, unwrapped.model)
    return True
