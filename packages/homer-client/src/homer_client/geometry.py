"""Rigid-body geometry on numpy arrays, shared by every part of HoMeR (pure numpy, import-light).

Quaternions are (w, x, y, z), Hamilton product, unit norm (``q`` and ``-q`` the same rotation). A
pose is a position (3,) in metres and a quaternion, as a matrix ``T = [[R(q), p], [0, 1]]``;
``a_from_b`` maps coordinates in frame b to frame a: ``x_a = a_from_b @ x_b``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def quat_norm(q: ArrayLike) -> float:
    """``|q|`` without overflow or underflow: ``s |q / s|`` with ``s = max |q_i|`` (0 for q = 0).

    A plain ``sqrt(sum q_i^2)`` is infinite for (1e200, 1e200, 0, 0), and ``q / inf`` is the zero
    quaternion; scaled first, the same direction normalises to (0.707, 0.707, 0, 0).
    """
    q = np.asarray(q, dtype=np.float64)
    scale = float(np.max(np.abs(q))) if q.size else 0.0
    return scale * float(np.linalg.norm(q / scale)) if scale > 0 else 0.0


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion with the same direction; raises ``ValueError`` if ``q`` is zero or not finite."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"a quaternion has 4 values (w, x, y, z), got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("quaternion has non-finite values")
    norm = quat_norm(q)
    if norm < 1e-9:
        raise ValueError("quaternion has zero norm and cannot be normalised")
    return q / norm


def quat_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` (rotation ``b`` first, then ``a``)."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Inverse of a unit quaternion."""
    q = np.asarray(q, dtype=np.float64)
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_canonical(q: ArrayLike) -> FloatArray:
    """The representative of ``{q, -q}`` with ``w >= 0`` (consistent sign for learning targets)."""
    q = np.asarray(q, dtype=np.float64)
    return -q if q[0] < 0 else q.copy()


def quat_to_matrix(q: ArrayLike) -> FloatArray:
    """3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = quat_normalize(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion (w, x, y, z), ``w >= 0``, of a 3x3 rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    return quat_canonical(q / np.linalg.norm(q))


def quat_from_axis_angle(axis: ArrayLike, angle_rad: float) -> FloatArray:
    """Rotation of ``angle_rad`` about the unit vector ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    half = 0.5 * angle_rad
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def quat_from_rotvec(rotvec: ArrayLike) -> FloatArray:
    """Exponential map: rotation vector (axis * angle, rad) to a unit quaternion."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return quat_normalize(np.concatenate([[1.0], 0.5 * rotvec]))
    return quat_from_axis_angle(rotvec / angle, angle)


def quat_to_rotvec(q: ArrayLike) -> FloatArray:
    """Logarithm map: unit quaternion to the rotation vector of its shortest rotation (angle <= pi)."""
    q = quat_canonical(quat_normalize(q))
    sin_half = float(np.linalg.norm(q[1:]))
    if sin_half < 1e-12:
        return 2.0 * q[1:]
    angle = 2.0 * np.arctan2(sin_half, q[0])
    return q[1:] / sin_half * angle


def quat_angle_between(a: ArrayLike, b: ArrayLike) -> float:
    """Geodesic angle (rad, in [0, pi]) between two orientations."""
    dot = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * float(np.arccos(min(1.0, dot)))


def quat_slerp(a: ArrayLike, b: ArrayLike, t: float) -> FloatArray:
    """Spherical linear interpolation from ``a`` (t=0) to ``b`` (t=1) along the shorter arc."""
    a = quat_normalize(a)
    b = quat_normalize(b)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:
        return quat_normalize(a + t * (b - a))
    theta = np.arccos(dot)
    return (np.sin((1 - t) * theta) * a + np.sin(t * theta) * b) / np.sin(theta)


def yaw_to_quat(yaw_rad: float) -> FloatArray:
    """Rotation about +z by ``yaw_rad``."""
    return np.array([np.cos(0.5 * yaw_rad), 0.0, 0.0, np.sin(0.5 * yaw_rad)])


def pose_to_matrix(position: ArrayLike, quaternion: ArrayLike) -> FloatArray:
    """4x4 homogeneous transform of a pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(quaternion)
    T[:3, 3] = np.asarray(position, dtype=np.float64)
    return T


def pose_vector_to_matrix(pose: ArrayLike) -> FloatArray:
    """4x4 transform of a pose vector (7,) ``[x y z qw qx qy qz]``."""
    pose = np.asarray(pose, dtype=np.float64)
    return pose_to_matrix(pose[:3], pose[3:])


def matrix_to_pose_vector(T: ArrayLike) -> FloatArray:
    """The pose vector (7,) ``[x y z qw qx qy qz]`` of a rigid 4x4 transform."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], matrix_to_quat(T[:3, :3])])


def planar_pose_to_matrix(pose: ArrayLike) -> FloatArray:
    """``P(x, y, theta)``: the 4x4 transform of a planar pose (a rotation about z, on the floor)."""
    x, y, theta = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def pose_in_planar_frame(base_pose: ArrayLike, pose_world: ArrayLike) -> FloatArray:
    """``inv(P(base_pose)) @ pose_world``: a world pose (7,) in the frame of a planar pose."""
    return matrix_to_pose_vector(invert_transform(planar_pose_to_matrix(base_pose)) @ pose_vector_to_matrix(pose_world))


def pose_from_planar_frame(base_pose: ArrayLike, pose_base: ArrayLike) -> FloatArray:
    """``P(base_pose) @ pose_base``: a pose (7,) given in a planar pose's frame, in the world."""
    return matrix_to_pose_vector(planar_pose_to_matrix(base_pose) @ pose_vector_to_matrix(pose_base))


def compose_planar(base_pose: ArrayLike, delta: ArrayLike) -> FloatArray:
    """``P(base) P(delta)`` as (x, y, theta): ``base`` moved by ``delta`` given in its own frame
    (theta not wrapped)."""
    x, y, theta = (float(v) for v in np.asarray(base_pose, dtype=np.float64).reshape(3))
    dx, dy, dtheta = (float(v) for v in np.asarray(delta, dtype=np.float64).reshape(3))
    c, s = np.cos(theta), np.sin(theta)
    return np.array([x + c * dx - s * dy, y + s * dx + c * dy, theta + dtheta])


def planar_delta(to: ArrayLike, origin: ArrayLike) -> FloatArray:
    """The inverse of :func:`compose_planar`: ``to`` (x, y, theta) seen from ``origin``,
    ``(R(-theta_o) (xy - xy_o), wrap(theta - theta_o))``."""
    to = np.asarray(to, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = to[0] - origin[0], to[1] - origin[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, np.remainder(to[2] - origin[2] + np.pi, 2 * np.pi) - np.pi])


def invert_transform(T: ArrayLike) -> FloatArray:
    """Inverse of a rigid 4x4 transform: ``b_from_a`` from ``a_from_b``."""
    T = np.asarray(T, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ p
    return out


def transform_points(a_from_b: ArrayLike, points_b: ArrayLike) -> FloatArray:
    """Apply a 4x4 transform to an (N, 3) array of points."""
    a_from_b = np.asarray(a_from_b, dtype=np.float64)
    points_b = np.asarray(points_b, dtype=np.float64)
    return points_b @ a_from_b[:3, :3].T + a_from_b[:3, 3]
