"""The real robot's fused point cloud: base RGB-D frames back-projected, cropped in the arm-mount frame.

Each depth pixel goes camera -> base (``frame.base_from_camera``) -> arm mount (the arm's base,
``homer_robot.frames``: 0.1199 m forward of and 0.3948 m above the base frame, axes parallel),
where HoMeR crops to a box (``HOMER_CROP_BOX``: x 0.2-1.0 m, y -0.5-0.5 m, z -0.35-0.3 m).
Back-projection is ``homer_keypoints.backproject.pixels_to_world`` (OpenCV pinhole).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from homer_keypoints.backproject import pixels_to_world, valid_depth_mask
from homer_robot.cameras.base import CameraError, CameraFrame, as_transform
from homer_robot.frames import base_from_arm_mount

BASE_FROM_ARM_MOUNT = base_from_arm_mount()
ARM_MOUNT_FROM_BASE = np.linalg.inv(BASE_FROM_ARM_MOUNT)


@dataclass(frozen=True)
class CropBox:
    """An axis-aligned box (metres) and the depth range a pixel must have to count."""

    x_m: tuple[float, float] = (0.2, 1.0)
    y_m: tuple[float, float] = (-0.5, 0.5)
    z_m: tuple[float, float] = (-0.35, 0.3)
    max_depth_m: float = 3.0

    def __post_init__(self) -> None:
        for name in ("x_m", "y_m", "z_m"):
            low, high = getattr(self, name)
            if not low < high:
                raise ValueError(f"CropBox.{name} needs low < high, got {(low, high)}")

    def mask(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which (N, 3) points lie in the box (bounds included)."""
        keep = np.ones(len(points), dtype=bool)
        for axis, (low, high) in enumerate((self.x_m, self.y_m, self.z_m)):
            keep &= (points[:, axis] >= low) & (points[:, axis] <= high)
        return keep


HOMER_CROP_BOX = CropBox()
"""HoMeR's real-robot crop (``envs/cfgs/real_*.yaml`` min_bound / max_bound), arm-mount frame."""


def fuse_point_cloud(
    frames: Sequence[CameraFrame],
    crop_box_arm_mount: CropBox = HOMER_CROP_BOX,
    world_from_base: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) float64 metres and colours (M, 3) float32 in [0, 1] of every frame, cropped.

    Each frame needs ``depth_m``, ``intrinsics`` and ``base_from_camera``; pixels with a finite depth
    in ``(0, max_depth_m]`` are back-projected and kept where they fall inside ``crop_box_arm_mount``
    (arm-mount frame). The points are returned in the frame the policies use: the world (the base
    odometry frame on the robot) when ``world_from_base`` (4, 4, e.g. from ``base_pose``) is given,
    else the base frame (floor, base centre, x forward, z up). Pixels stack frame by frame, row-major.

    Frame conventions differ from the simulator's ``homer.clients.sim.pointcloud.fuse_frames``: that
    one crops x, y in the base frame and z as height above the floor (world), and knows cameras by
    ``world_from_camera``; this one, like HoMeR on the real robot, crops one 3D box in the arm-mount
    frame with calibrated ``base_from_camera``. Downsampling to the policy's ``num_points`` is the
    caller's (``homer.clients.sim.pointcloud.sample_point_cloud``).
    """
    world_from_arm_mount = BASE_FROM_ARM_MOUNT
    if world_from_base is not None:
        world_from_arm_mount = as_transform(world_from_base, "world_from_base") @ BASE_FROM_ARM_MOUNT
    points_parts: list[np.ndarray] = []
    colour_parts: list[np.ndarray] = []
    for frame in frames:
        missing = [field for field in ("depth_m", "intrinsics", "base_from_camera") if getattr(frame, field) is None]
        if missing:
            raise CameraError(f"fusing a point cloud needs {', '.join(missing)} of camera {frame.name!r}")
        depth = frame.depth_m
        rows, columns = np.nonzero(valid_depth_mask(depth, crop_box_arm_mount.max_depth_m))
        arm_mount_from_camera = ARM_MOUNT_FROM_BASE @ frame.base_from_camera
        points = pixels_to_world(columns, rows, depth[rows, columns], frame.intrinsics, arm_mount_from_camera)
        inside = crop_box_arm_mount.mask(points)
        points_parts.append(points[inside])
        colour_parts.append(frame.rgb[rows[inside], columns[inside]])
    if not points_parts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.float32)
    points = np.concatenate(points_parts, axis=0)
    points = points @ world_from_arm_mount[:3, :3].T + world_from_arm_mount[:3, 3]
    colours = np.concatenate(colour_parts, axis=0).astype(np.float32) / np.float32(255.0)
    return points, colours
