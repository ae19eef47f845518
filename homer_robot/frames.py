"""The frames between the policy, the whole-body controller and TidyBot++'s base and arm servers.

Planar poses are ``(x, y, theta)`` (m, m, rad); ``P(x, y, theta)`` is the 4x4 transform
``[[Rz(theta), (x, y, 0)], [0, 1]]``. Frames (z up everywhere):

- **world**: the policy's frame (the simulator's world; on the robot, where the base stood at
  episode start). **odom**: the base server's odometry frame, zeroed by ``Base.reset()``; the
  server's ``base_pose`` and its targets are in odom. ``world_from_odom`` is fixed at episode
  start, identity by default: ``P(base_pose_world) = world_from_odom @ P(base_pose_odom)``,
  so ``theta_world = theta_odom + theta_wo`` (not wrapped: odometry's heading is continuous).
- **base**: ``base_link``, on the floor under the base centre, x forward, y left.
- **arm mount**: the Kinova's base frame, where the arm server reports ``arm_pos``/``arm_quat``:
  ``base_from_arm_mount = Trans(ARM_X_OFFSET_M, 0, BASE_HEIGHT_M)`` (no rotation).

Joints: the controller's model (``homer_wbc.robot_model``) keeps continuous joints 1, 3, 5, 7
unbounded and joints 2, 4, 6 within symmetric limits below pi; the arm server reports
``get_qpos`` wrapped to [-pi, pi) and takes ``arm_qpos`` as ``q mod 2 pi`` (HoMeR's convention;
its controller unwraps each target to the equivalent nearest the measured joint).
"""

from __future__ import annotations

import numpy as np
from homer_client import geometry
from numpy.typing import ArrayLike, NDArray

from homer_wbc.robot_model import ARM_JOINTS, ARM_LINKS, TIDYBOT_ARM_MOUNT

FloatArray = NDArray[np.float64]

ARM_X_OFFSET_M = TIDYBOT_ARM_MOUNT.forward_m  # arm mount ahead of the base centre (HoMeR's constants.ARM_X_OFFSET)
BASE_HEIGHT_M = TIDYBOT_ARM_MOUNT.height_m  # arm mount above the floor (constants.BASE_HEIGHT)
TWO_PI = 2.0 * np.pi

ARM_JOINT_CONTINUOUS: tuple[bool, ...] = tuple(link.limit_rad is None for link in ARM_LINKS)
"""Per arm joint (``ARM_JOINTS`` order, joint_1 .. joint_7): True where the joint has no position limit."""


def planar_pose_to_matrix(pose: ArrayLike) -> FloatArray:
    """``P(x, y, theta)``: the 4x4 transform of a planar pose."""
    return geometry.planar_pose_to_matrix(_vector(pose, 3, "planar pose (x, y, theta)"))


def matrix_to_planar_pose(transform: ArrayLike, theta_reference: float = 0.0) -> FloatArray:
    """``(x, y, theta)`` of a planar 4x4 transform; ``theta`` the 2 pi-equivalent nearest ``theta_reference``.

    Raises ``ValueError`` when the transform is not a rotation about z with no z translation.
    """
    T = np.asarray(transform, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"a transform is 4x4, got shape {T.shape}")
    if not (np.allclose(T[2, :3], [0.0, 0.0, 1.0], atol=1e-9) and abs(T[2, 3]) < 1e-9):
        raise ValueError("the transform is not planar (a rotation about z, no z translation)")
    theta = float(np.arctan2(T[1, 0], T[0, 0]))
    theta = theta_reference + wrap_to_pi(theta - theta_reference)
    return np.array([T[0, 3], T[1, 3], theta])


def world_from_odom_at_episode_start(base_pose_odom: ArrayLike | None = None) -> FloatArray:
    """``world_from_odom`` fixed at episode start: world is the base frame at that moment.

    ``None`` (the base server was just reset, so the base is at the odometry origin) gives the
    identity; otherwise ``P(base_pose_odom)^-1``, which puts the base at the world origin facing +x.
    """
    if base_pose_odom is None:
        return np.eye(4)
    return np.linalg.inv(planar_pose_to_matrix(base_pose_odom))


def base_pose_world_from_odom(base_pose_odom: ArrayLike, world_from_odom: ArrayLike | None = None) -> FloatArray:
    """``P(base_pose_world) = world_from_odom @ P(base_pose_odom)``; theta stays continuous."""
    pose = _vector(base_pose_odom, 3, "base_pose_odom")
    if world_from_odom is None:
        return pose.copy()
    W = np.asarray(world_from_odom, dtype=np.float64)
    theta_wo = matrix_to_planar_pose(W)[2]
    return matrix_to_planar_pose(W @ planar_pose_to_matrix(pose), theta_reference=pose[2] + theta_wo)


def base_pose_odom_from_world(base_pose_world: ArrayLike, world_from_odom: ArrayLike | None = None) -> FloatArray:
    """The inverse of :func:`base_pose_world_from_odom`: the odom pose to send as a base target."""
    pose = _vector(base_pose_world, 3, "base_pose_world")
    if world_from_odom is None:
        return pose.copy()
    W = np.asarray(world_from_odom, dtype=np.float64)
    theta_wo = matrix_to_planar_pose(W)[2]
    return matrix_to_planar_pose(np.linalg.inv(W) @ planar_pose_to_matrix(pose), theta_reference=pose[2] - theta_wo)


def base_from_arm_mount() -> FloatArray:
    """The arm mount (the arm server's frame) in the base frame: ``Trans(ARM_X_OFFSET_M, 0, BASE_HEIGHT_M)``.

    The real robot's, and so the stand-in's and the controller's under ``--robot tidybot``
    (``robot_model.TIDYBOT_ARM_MOUNT``); the simulator mounts the arm at ``robot_model.SIM_ARM_MOUNT``.
    """
    T = np.eye(4)
    T[:3, 3] = (ARM_X_OFFSET_M, 0.0, BASE_HEIGHT_M)
    return T


def world_from_arm_mount(base_pose_world: ArrayLike) -> FloatArray:
    """``P(base_pose_world) @ base_from_arm_mount()``: where the arm server's poses are, in the world."""
    return planar_pose_to_matrix(base_pose_world) @ base_from_arm_mount()


def wrap_to_pi(angle_rad: ArrayLike) -> FloatArray:
    """Angles wrapped to [-pi, pi), as the arm server's ``get_qpos``: ``(q + pi) mod 2 pi - pi``."""
    return np.mod(np.asarray(angle_rad, dtype=np.float64) + np.pi, TWO_PI) - np.pi


def arm_q_to_model(q_arm: ArrayLike, model_q_reference: ArrayLike) -> FloatArray:
    """The arm server's joints (7,) (any 2 pi-equivalent, e.g. ``get_qpos``) as the controller's model joints.

    Continuous joints take the 2 pi-equivalent nearest ``model_q_reference`` (7,), the model's
    current arm joints, so that the model's unbounded joints never jump by 2 pi; limited joints
    (ranges inside (-pi, pi)) take the one value in [-pi, pi).
    """
    q = _vector(q_arm, len(ARM_JOINTS), "q_arm")
    reference = _vector(model_q_reference, len(ARM_JOINTS), "model_q_reference")
    continuous = np.array(ARM_JOINT_CONTINUOUS)
    return np.where(continuous, reference + wrap_to_pi(q - reference), wrap_to_pi(q))


def model_q_to_arm_command(q: ArrayLike) -> FloatArray:
    """Model arm joints (7,) as the arm server's ``arm_qpos``: ``q mod 2 pi``, in [0, 2 pi)."""
    command = np.mod(_vector(q, len(ARM_JOINTS), "arm joints"), TWO_PI)
    return np.where(command >= TWO_PI, 0.0, command)  # -1e-17 mod 2 pi rounds to 2 pi


def _vector(value: ArrayLike, size: int, name: str) -> FloatArray:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return array


__all__ = [
    "ARM_JOINT_CONTINUOUS",
    "ARM_X_OFFSET_M",
    "BASE_HEIGHT_M",
    "arm_q_to_model",
    "base_from_arm_mount",
    "base_pose_odom_from_world",
    "base_pose_world_from_odom",
    "matrix_to_planar_pose",
    "model_q_to_arm_command",
    "planar_pose_to_matrix",
    "world_from_arm_mount",
    "world_from_odom_at_episode_start",
    "wrap_to_pi",
]
