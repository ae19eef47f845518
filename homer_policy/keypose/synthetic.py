"""Synthetic keypose samples with the keys and frames of ``KeyposeSamples``, for tests and benchmarks.

A grey table-top patch (z = 0.4 m, world frame) with a red 5 cm cube at a random position and
yaw. The salient point is the cube's top centre; the target is 5 cm above it, the gripper
pointing down and turned by the cube's yaw, closed; the next mode is dense.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from homer_client.geometry import quat_canonical, quat_multiply, yaw_to_quat

TABLE_Z_M = 0.4
CUBE_SIDE_M = 0.05
DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: gripper z axis pointing down


def keypose_sample(rng: np.random.Generator, num_points: int = 1024) -> dict[str, Any]:
    """One sample: a (num_points, 6) cloud (a quarter of it on the cube), its annotation and proprio."""
    centre = np.array([rng.uniform(0.3, 0.7), rng.uniform(-0.2, 0.2), TABLE_Z_M + 0.5 * CUBE_SIDE_M])
    yaw = rng.uniform(-np.pi / 2, np.pi / 2)
    num_cube = num_points // 4
    table = np.column_stack(
        [
            rng.uniform(0.1, 0.9, num_points - num_cube),
            rng.uniform(-0.4, 0.4, num_points - num_cube),
            np.full(num_points - num_cube, TABLE_Z_M),
        ]
    )
    local = rng.uniform(-0.5, 0.5, size=(num_cube, 3)) * CUBE_SIDE_M
    face = rng.integers(0, 3, num_cube)
    local[np.arange(num_cube), face] = np.sign(local[np.arange(num_cube), face]) * 0.5 * CUBE_SIDE_M
    c, s = np.cos(yaw), np.sin(yaw)
    cube = local @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + centre
    rgb = np.concatenate([np.full((num_points - num_cube, 3), 0.5), np.tile([0.9, 0.1, 0.1], (num_cube, 1))])
    cloud = np.column_stack([np.concatenate([table, cube]), rgb]).astype(np.float32)
    salient = centre + np.array([0.0, 0.0, 0.5 * CUBE_SIDE_M])
    quat = quat_canonical(quat_multiply(yaw_to_quat(yaw), DOWN))
    ee = np.array([0.5, 0.0, 0.8, 0.0, 1.0, 0.0, 0.0, 0.0])
    return {
        "point_cloud": cloud[rng.permutation(num_points)],
        "proprio": ee.astype(np.float32),
        "salient_point": salient.astype(np.float32),
        "target_position": (salient + np.array([0.0, 0.0, 0.05])).astype(np.float32),
        "target_quaternion": quat.astype(np.float32),
        "target_gripper": np.float32(1.0),
        "next_mode": np.int64(1),
    }


def keypose_samples(count: int, seed: int = 0, num_points: int = 1024) -> list[dict[str, Any]]:
    """``count`` samples drawn from ``default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    return [keypose_sample(rng, num_points) for _ in range(count)]
