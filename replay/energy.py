"""Trajectory energy for HEREBP (Zhao & Tresp 2018, "Energy-Based Hindsight Experience
Prioritization").

The energy of the achieved-goal trajectory at step t (unit mass and inertia) is

    E_t = w_p * g * max(z_t - z_0, 0)          potential: height gained (goals with a height)
        + w_k * 0.5 * |(x_{t+1} - x_t) / dt|^2  kinetic: velocity of the goal's positions
        + w_r * 0.5 * (angle(q_t -> q_{t+1}) / dt)^2   rotational (goals with a quaternion)

Each step contributes its energy increase clipped to [0, clip]; a trajectory's energy is the sum,
and episodes are drawn from B_o in proportion to it (a small floor keeps every episode
reachable).

Which terms exist depends on the goal's layout, stated in each env's registry entry (the paper
notes that SawyerDoor has neither height nor rotation, so only kinetic energy remains):
- `points3`: one or more 3-D points, z the last coordinate (Fetch*, SawyerReach, HandReach'
  five fingertips): potential + kinetic per point, summed.
- `pose7`: position (3) + quaternion (4) (HandManipulate*): potential + kinetic of the position,
  rotational of the quaternion.
- `planar` (2-D goals: Point2DLargeEnv, Reacher, PointMaze) and `vector` (any other size, e.g.
  SawyerDoor's 1-D handle position): kinetic only — no height, no rotation.
"""

from __future__ import annotations

import numpy as np

GRAVITY = 9.81
FLOOR = 1e-6


def _quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (w, x, y, z), [...]."""
    dot = np.abs(np.sum(q1 * q2, axis=-1)) / (
        np.linalg.norm(q1, axis=-1) * np.linalg.norm(q2, axis=-1) + 1e-12)
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


def step_energy(ag: np.ndarray, layout: str, dt: float) -> np.ndarray:
    """Energy at each step of achieved-goal trajectories ag [E, T+1, G] -> [E, T]."""
    ag = np.asarray(ag, np.float64)
    if layout == "pose7":
        pos, quat = ag[..., :3], ag[..., 3:7]
    else:
        pos, quat = ag, None
    if layout in ("points3", "pose7"):
        pts = pos.reshape(*pos.shape[:-1], -1, 3)  # [E, T+1, P, 3]
        height = np.maximum(pts[:, :-1, :, 2] - pts[:, :1, :, 2], 0.0).sum(-1)
        potential = GRAVITY * height
        vel = (pts[:, 1:] - pts[:, :-1]) / dt
        kinetic = 0.5 * np.square(vel).sum(axis=(-1, -2))
    else:
        potential = np.zeros(ag.shape[:-1])[:, :-1]
        kinetic = 0.5 * np.square((pos[:, 1:] - pos[:, :-1]) / dt).sum(-1)
    energy = potential + kinetic
    if quat is not None:
        omega = _quat_angle(quat[:, :-1], quat[:, 1:]) / dt
        energy = energy + 0.5 * np.square(omega)
    return energy


def trajectory_energy(ag: np.ndarray, layout: str, dt: float, clip: float) -> np.ndarray:
    """Sum over steps of the energy increase, each clipped to [0, clip]: [E]."""
    e = step_energy(ag, layout, dt)
    increase = np.diff(e, axis=1, prepend=np.zeros((e.shape[0], 1)))
    return np.clip(increase, 0.0, clip).sum(axis=1)


def episode_probs(energy: np.ndarray) -> np.ndarray:
    w = np.asarray(energy, np.float64) + FLOOR
    return w / w.sum()
