"""RGB-D (and segmentation) cameras of the simulated robot, in the OpenCV convention.

The camera frame is OpenCV's (x right, y down, z forward), MuJoCo's turned by ``diag(1, -1, -1)``:
``world_from_camera = [[R_mj @ diag(1, -1, -1), p], [0, 1]]``. From MuJoCo's ``fovy``:
``f = (H / 2) / tan(fovy / 2)``, ``K = [[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]``, pixel
``(u, v)`` = (column, row) naming the pixel's centre. Depth ``z`` is metres along the optical axis
(the far clip where nothing is seen); ``(u, v, z)`` back-projects to ``((u - cx) z / fx, (v - cy) z
/ fy, z)``. Rendering is offscreen EGL with shadows and reflections off (5x faster on the CPU).
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass

# Offscreen rendering needs EGL on headless machines; MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

# MuJoCo camera axes (x right, y up, z backward) to OpenCV's (x right, y down, z forward).
MUJOCO_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])
BACKGROUND_SEGMENT_ID = 0
# One thread renders at a time in a process: Mesa's EGL drivers crash (segfault in glReadPixels)
# when several threads render with their own contexts at once, as concurrent evaluations do.
_RENDER_LOCK = threading.Lock()
BACKGROUND_SEGMENT_NAME = "background"


def intrinsics_from_fovy(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(3, 3) pinhole matrix of a MuJoCo camera with vertical field of view ``fovy_deg`` (see module doc)."""
    if not (0.0 < fovy_deg < 180.0):
        raise ValueError(f"fovy must be in (0, 180) degrees, got {fovy_deg}")
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    focal_px = 0.5 * height / math.tan(0.5 * math.radians(fovy_deg))
    return np.array([[focal_px, 0.0, 0.5 * (width - 1)], [0.0, focal_px, 0.5 * (height - 1)], [0.0, 0.0, 1.0]])


def world_from_camera_opencv(data: mujoco.MjData, camera: str) -> np.ndarray:
    """(4, 4) pose of ``camera`` in the world, OpenCV axes (needs ``mj_kinematics`` to be current)."""
    cam = data.cam(camera)
    transform = np.eye(4)
    transform[:3, :3] = cam.xmat.reshape(3, 3) @ MUJOCO_FROM_OPENCV
    transform[:3, 3] = cam.xpos
    return transform


def backproject_depth(depth_m: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """(H, W, 3) world coordinates of every pixel of a depth image (formula in the module doc)."""
    depth_m = np.asarray(depth_m, dtype=np.float64)
    if depth_m.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image, got shape {depth_m.shape}")
    height, width = depth_m.shape
    fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
    rays_x = (np.arange(width, dtype=np.float64) - cx) / fx
    rays_y = (np.arange(height, dtype=np.float64) - cy) / fy
    # world = R (z * ray) + t, with ray = (rx, ry, 1): sum the three columns of R scaled per axis.
    rotation, translation = world_from_camera[:3, :3], world_from_camera[:3, 3]
    directions = (
        rays_x[None, :, None] * rotation[:, 0] + rays_y[:, None, None] * rotation[:, 1] + rotation[:, 2]
    )  # (H, W, 3): R @ (rx, ry, 1)
    return depth_m[:, :, None] * directions + translation


def project_points(points_world: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray) -> np.ndarray:
    """(N, 3) world points to (N, 2) pixel coordinates (u, v) and their depth: returns (N, 3) ``(u, v, z)``."""
    points_world = np.atleast_2d(np.asarray(points_world, dtype=np.float64))
    rotation, translation = world_from_camera[:3, :3], world_from_camera[:3, 3]
    points_camera = (points_world - translation) @ rotation  # R^T (p - t), row-wise
    z = points_camera[:, 2]
    u = intrinsics[0, 0] * points_camera[:, 0] / z + intrinsics[0, 2]
    v = intrinsics[1, 1] * points_camera[:, 1] / z + intrinsics[1, 2]
    return np.stack([u, v, z], axis=1)


@dataclass(frozen=True)
class CameraFrame:
    """One camera's images and calibration at one instant.

    ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float32 or None; ``segmentation`` (H, W) int32
    semantic ids or None; ``intrinsics`` (3, 3); ``world_from_camera`` (4, 4), OpenCV axes.
    """

    rgb: np.ndarray
    depth_m: np.ndarray | None
    segmentation: np.ndarray | None
    intrinsics: np.ndarray
    world_from_camera: np.ndarray


class SegmentLabeler:
    """Maps MuJoCo's per-pixel (object id, object type) to semantic ids of named bodies.

    ``body_to_name`` (body name -> semantic name, the task's ``segment_names()``) is turned into
    ids ``1..K`` in sorted order of the distinct semantic names; id 0 is everything else
    (floor, robot, sky). A geom belongs to the semantic object of its body.
    """

    def __init__(self, model: mujoco.MjModel, body_to_name: dict[str, str]) -> None:
        names = sorted(set(body_to_name.values()))
        self.id_to_name: dict[int, str] = {BACKGROUND_SEGMENT_ID: BACKGROUND_SEGMENT_NAME}
        self.id_to_name.update({index: name for index, name in enumerate(names, start=1)})
        name_to_id = {name: index for index, name in self.id_to_name.items()}
        body_ids = np.full(model.nbody, BACKGROUND_SEGMENT_ID, dtype=np.int32)
        for body, name in body_to_name.items():
            body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
            if body_id < 0:
                raise ValueError(f"segment_names() names body {body!r}, which the model does not have")
            body_ids[body_id] = name_to_id[name]
        # Index 0 is "no geom" (MuJoCo's -1), then geom ids shifted by one.
        self._geom_lut = np.concatenate([[BACKGROUND_SEGMENT_ID], body_ids[model.geom_bodyid]]).astype(np.int32)

    def label(self, object_ids_and_types: np.ndarray) -> np.ndarray:
        """(H, W) int32 semantic ids from ``Renderer``'s (H, W, 2) segmentation output."""
        object_ids = object_ids_and_types[:, :, 0]
        is_geom = object_ids_and_types[:, :, 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
        return self._geom_lut[np.where(is_geom, object_ids + 1, 0)]


class CameraRenderer:
    """Offscreen renders of one compiled model's cameras; one ``mujoco.Renderer`` per image size.

    The renderers hold GL resources of this model: call ``close()`` before dropping the model.
    """

    def __init__(self, model: mujoco.MjModel, labeler: SegmentLabeler | None = None) -> None:
        self.model = model
        self.labeler = labeler
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

    def _renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (int(height), int(width))
        if key not in self._renderers:
            offscreen = (self.model.vis.global_.offheight, self.model.vis.global_.offwidth)
            if key[0] > offscreen[0] or key[1] > offscreen[1]:
                raise ValueError(
                    f"image size {key[0]}x{key[1]} exceeds the model's offscreen buffer "
                    f"{offscreen[0]}x{offscreen[1]} (spec.visual.global_.offheight/offwidth)"
                )
            self._renderers[key] = mujoco.Renderer(self.model, height=key[0], width=key[1])
        return self._renderers[key]

    @staticmethod
    def _update(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str) -> None:
        renderer.update_scene(data, camera)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render_rgb(self, data: mujoco.MjData, camera: str, height: int, width: int) -> np.ndarray:
        """(H, W, 3) uint8 colour image of ``camera``."""
        with _RENDER_LOCK:
            renderer = self._renderer(height, width)
            renderer.disable_depth_rendering()
            renderer.disable_segmentation_rendering()
            self._update(renderer, data, camera)
            return renderer.render()

    def capture(
        self, data: mujoco.MjData, camera: str, height: int, width: int, depth: bool = True, segmentation: bool = False
    ) -> CameraFrame:
        """Colour, optionally depth (metres along the optical axis) and semantic segmentation.

        One scene update serves every image kind: the scene only depends on ``data`` and the camera.
        """
        if segmentation and self.labeler is None:
            raise ValueError("segmentation was requested but this CameraRenderer has no SegmentLabeler")
        with _RENDER_LOCK:
            renderer = self._renderer(height, width)
            self._update(renderer, data, camera)
            renderer.disable_depth_rendering()
            renderer.disable_segmentation_rendering()
            rgb = renderer.render()
            depth_m = None
            if depth:
                renderer.enable_depth_rendering()
                depth_m = renderer.render()
                renderer.disable_depth_rendering()
            segmentation_ids = None
            if segmentation:
                renderer.enable_segmentation_rendering()
                segmentation_ids = renderer.render()
                renderer.disable_segmentation_rendering()
        labels = None if segmentation_ids is None else self.labeler.label(segmentation_ids)  # type: ignore[union-attr]
        fovy_deg = float(self.model.cam_fovy[self.model.camera(camera).id])
        return CameraFrame(
            rgb=rgb,
            depth_m=depth_m,
            segmentation=labels,
            intrinsics=intrinsics_from_fovy(fovy_deg, height, width),
            world_from_camera=world_from_camera_opencv(data, camera),
        )

    def close(self) -> None:
        """Frees every renderer's GL context."""
        with _RENDER_LOCK:
            for renderer in self._renderers.values():
                renderer.close()
            self._renderers.clear()
