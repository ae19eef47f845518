"""Keypose execution: the straight-line, slerped path from the measured end-effector pose to a keypose.

A keypose is an absolute end-effector target (world frame), reached over several control steps.
Re-planned from the *measured* pose every step (so a lagging controller does not matter):

    d = p_goal - p_now,   s = min(1, max_step_m / |d|),   s_rot = min(1, max_step_rad / angle(q_now, q_goal))
    p_step = p_now + s d,  q_step = slerp(q_now, q_goal, min(s, s_rot))

The scripted experts (``homer.clients.sim``) and the hybrid agent both use it, so demonstrations
and roll-outs move alike.
"""

from __future__ import annotations

import math

import numpy as np
from homer_client.geometry import quat_angle_between, quat_normalize, quat_slerp
from numpy.typing import ArrayLike, NDArray

MAX_STEP_M = 0.10
MAX_STEP_RAD = np.deg2rad(20.0)
TOLERANCE_M = 0.01
TOLERANCE_RAD = np.deg2rad(5.0)


def interpolation_step(
    ee_pose_world: ArrayLike,
    keypose_world: ArrayLike,
    max_step_m: float = MAX_STEP_M,
    max_step_rad: float = MAX_STEP_RAD,
) -> NDArray[np.float64]:
    """Next control-step target (7,) = position + quaternion (w x y z) toward ``keypose_world``.

    The orientation keeps pace with the position and turns at most ``max_step_rad`` a step.
    """
    now = np.asarray(ee_pose_world, dtype=np.float64)
    goal = np.asarray(keypose_world, dtype=np.float64)
    if now.shape != (7,) or goal.shape != (7,):
        raise ValueError(f"poses are (7,) = position + quaternion, got {now.shape} and {goal.shape}")
    delta = goal[:3] - now[:3]
    distance_m = float(np.linalg.norm(delta))
    s = 1.0 if distance_m <= max_step_m else max_step_m / distance_m
    angle_rad = quat_angle_between(now[3:], goal[3:])
    s_rot = 1.0 if angle_rad <= max_step_rad else max_step_rad / angle_rad
    out = np.empty(7)
    out[:3] = now[:3] + s * delta
    out[3:] = quat_normalize(quat_slerp(now[3:], goal[3:], min(s, s_rot)))
    return out


def keypose_reached(
    ee_pose_world: ArrayLike,
    keypose_world: ArrayLike,
    tolerance_m: float = TOLERANCE_M,
    tolerance_rad: float = TOLERANCE_RAD,
) -> bool:
    """Whether the measured pose is within the position and orientation tolerance of the keypose."""
    now = np.asarray(ee_pose_world, dtype=np.float64)
    goal = np.asarray(keypose_world, dtype=np.float64)
    return bool(
        np.linalg.norm(goal[:3] - now[:3]) <= tolerance_m and quat_angle_between(now[3:], goal[3:]) <= tolerance_rad
    )


def planar_pose_reached(base_pose: ArrayLike, goal_pose: ArrayLike, tolerance_m: float, tolerance_rad: float) -> bool:
    """Whether a planar pose (x, y, theta) is within ``tolerance_m`` and ``tolerance_rad`` (the
    shorter way round) of its goal."""
    now = np.asarray(base_pose, dtype=np.float64)
    goal = np.asarray(goal_pose, dtype=np.float64)
    heading_error = abs(math.remainder(float(now[2] - goal[2]), math.tau))
    return bool(np.linalg.norm(goal[:2] - now[:2]) <= tolerance_m and heading_error <= tolerance_rad)


def base_step_toward(base_now: ArrayLike, base_target: ArrayLike, max_step: ArrayLike) -> NDArray[np.float64]:
    """The planar base pose one control period later, moving from ``base_now`` toward ``base_target``
    (both ``(x m, y m, theta rad)`` in one frame) by at most ``max_step`` per axis (velocity limit x
    period), the heading the shorter way round: ``base_now + clip(wrap(base_target - base_now), -max_step, max_step)``."""
    now = np.asarray(base_now, dtype=np.float64)
    delta = np.asarray(base_target, dtype=np.float64) - now
    delta[2] = (delta[2] + np.pi) % (2.0 * np.pi) - np.pi
    bound = np.asarray(max_step, dtype=np.float64)
    return now + np.clip(delta, -bound, bound)
