"""Fused, cropped, farthest-point-sampled point clouds from calibrated RGB-D frames (numpy, world frame, m).

Each depth image is back-projected (``cameras.backproject_depth``), pixels with ``0 < z <
max_depth_m`` kept, and the points cropped to the workspace (``WorkspaceCrop``: world ``z`` off the
floor, an ``x, y`` box in the base frame that travels with the robot); ``sample_point_cloud`` then
reduces them to ``num_points`` by farthest-point sampling, deterministic (no random seed).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from homer.clients.sim.cameras import CameraFrame


@dataclass(frozen=True)
class WorkspaceCrop:
    """The box that points must lie in: ``x, y`` in the base frame, ``z`` in the world (metres)."""

    x_range_m: tuple[float, float] = (-0.6, 2.5)
    y_range_m: tuple[float, float] = (-1.5, 1.5)
    min_height_m: float = 0.02
    max_height_m: float = 2.0
    max_depth_m: float = 5.0

    def __post_init__(self) -> None:
        for name, (low, high) in (("x_range_m", self.x_range_m), ("y_range_m", self.y_range_m)):
            if not low < high:
                raise ValueError(f"WorkspaceCrop.{name} needs low < high, got {(low, high)}")
        if not self.min_height_m < self.max_height_m:
            raise ValueError(
                f"WorkspaceCrop needs min_height_m < max_height_m, got {self.min_height_m} >= {self.max_height_m}"
            )
        if not self.max_depth_m > 0:
            raise ValueError(f"WorkspaceCrop.max_depth_m must be positive, got {self.max_depth_m}")

    def mask(self, points_world: np.ndarray, world_from_base: np.ndarray) -> np.ndarray:
        """(N,) bool: which world points lie inside the crop (base pose ``world_from_base`` (4, 4))."""
        z = points_world[:, 2]
        keep = (z >= self.min_height_m) & (z <= self.max_height_m)
        offset_xy = points_world[:, :2] - world_from_base[:2, 3]
        rotation_xy = world_from_base[:2, :2]  # base yaw only: the base stays level
        base_xy = offset_xy @ rotation_xy  # R^T (p - t), row-wise
        keep &= (base_xy[:, 0] >= self.x_range_m[0]) & (base_xy[:, 0] <= self.x_range_m[1])
        keep &= (base_xy[:, 1] >= self.y_range_m[0]) & (base_xy[:, 1] <= self.y_range_m[1])
        return keep


def fuse_frames(
    frames: Sequence[CameraFrame], crop: WorkspaceCrop, world_from_base: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (M, 3) float64 and colours (M, 3) float32 in [0, 1] of every frame, cropped.

    Each frame needs a depth image. Pixels are stacked frame by frame in row-major order. The
    world height of every pixel is computed first (``z = depth * (R @ ray)_z + t_z``), and only
    the pixels that pass the depth and height tests (not the floor, usually most of the image)
    are back-projected in full.
    """
    points_parts: list[np.ndarray] = []
    colour_parts: list[np.ndarray] = []
    for frame in frames:
        if frame.depth_m is None:
            raise ValueError("fusing a point cloud needs depth images; render the cameras with depth=True")
        height, width = frame.depth_m.shape
        K, rotation, translation = frame.intrinsics, frame.world_from_camera[:3, :3], frame.world_from_camera[:3, 3]
        rays_x = (np.arange(width, dtype=np.float64) - K[0, 2]) / K[0, 0]
        rays_y = (np.arange(height, dtype=np.float64) - K[1, 2]) / K[1, 1]
        depth = frame.depth_m.astype(np.float64).ravel()
        ray_z_world = (rays_y[:, None] * rotation[2, 1] + (rays_x[None, :] * rotation[2, 0] + rotation[2, 2])).ravel()
        z_world = depth * ray_z_world + translation[2]
        keep = (
            (depth > 0) & (depth < crop.max_depth_m) & (z_world >= crop.min_height_m) & (z_world <= crop.max_height_m)
        )
        pixels = np.flatnonzero(keep)
        rays = np.column_stack([rays_x[pixels % width], rays_y[pixels // width], np.ones(len(pixels))])
        points = (depth[pixels, None] * rays) @ rotation.T + translation
        inside = crop.mask(points, world_from_base)
        points_parts.append(points[inside])
        colour_parts.append(frame.rgb.reshape(-1, 3)[pixels[inside]])
    points = np.concatenate(points_parts, axis=0)
    colours = np.concatenate(colour_parts, axis=0).astype(np.float32) / np.float32(255.0)
    return points, colours


def voxel_downsample_indices(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Sorted indices of one point per occupied voxel of edge ``voxel_size_m`` (the lowest index in each).

    Voxel keys ``k`` are combined with point indices ``i`` as ``k * M + i`` so that one plain
    (unstable, fast) sort orders points by voxel and, within a voxel, by index.
    """
    if voxel_size_m <= 0:
        raise ValueError(f"voxel size must be positive, got {voxel_size_m}")
    count = len(points)
    cells = ((points - points.min(axis=0)) / voxel_size_m).astype(np.int64)  # >= 0: truncation = floor
    dims = cells.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) * count >= 2.0**62:
        raise ValueError(f"voxel grid too fine for this cloud: edge {voxel_size_m} m gives {dims.tolist()} voxels")
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    ordered = np.sort(keys * count + np.arange(count))
    voxel_of = ordered // count
    first_in_voxel = np.empty(count, dtype=bool)
    first_in_voxel[0] = True
    np.not_equal(voxel_of[1:], voxel_of[:-1], out=first_in_voxel[1:])
    return np.sort(ordered[first_in_voxel] % count)


def farthest_point_indices(points: np.ndarray, num_points: int) -> np.ndarray:
    """Indices of ``min(num_points, M)`` distinct points chosen by farthest-point sampling.

    Greedy: start at the point farthest from the centroid; each next point maximises the squared
    distance to the chosen set, ``d_i = min_j |p_i - p_j|^2``. Squared distances to a new pick
    ``p_k`` come from one float32 matrix-vector product of lifted coordinates,
    ``(-2 p_i, 1, |p_i|^2) . (p_k, |p_k|^2, 1) = |p_i - p_k|^2``, with the points centred on
    their bounding box first: the rounding error is ~1e-7 of the cloud's squared half-extent
    (~1e-6 m^2 for a 4 m wide cloud), so picks are exact up to near-ties at that level.
    """
    points = np.asarray(points, dtype=np.float64)
    count = len(points)
    if count == 0:
        raise ValueError("farthest-point sampling needs at least one point")
    take = min(int(num_points), count)
    centred = points - 0.5 * (points.min(axis=0) + points.max(axis=0))
    squared_norms = np.einsum("ij,ij->i", centred, centred)
    lifted_rows = np.column_stack([-2.0 * centred, np.ones(count), squared_norms]).astype(np.float32)  # (M, 5)
    lifted_picks = np.column_stack([centred, squared_norms, np.ones(count)]).astype(np.float32)  # (M, 5)
    chosen = np.empty(take, dtype=np.int64)
    min_distance = np.full(count, np.inf, dtype=np.float32)
    distance = np.empty(count, dtype=np.float32)
    from_centroid = points - points.mean(axis=0)
    index = int(np.argmax(np.einsum("ij,ij->i", from_centroid, from_centroid)))
    for k in range(take):
        chosen[k] = index
        np.dot(lifted_rows, lifted_picks[index], out=distance)
        np.minimum(min_distance, distance, out=min_distance)
        min_distance[index] = -1.0  # never pick a point twice, even if rounding leaves it > 0
        index = int(np.argmax(min_distance))
    return chosen


def sample_point_cloud(
    points: np.ndarray,
    colours: np.ndarray,
    num_points: int,
    max_candidates: int = 4096,
    voxel_size_m: float = 0.005,
) -> np.ndarray:
    """(num_points, 6) float32 ``xyz rgb``: voxel pre-filter to ``<= max_candidates``, then FPS.

    Exact FPS costs ``O(num_points * M)``, so a larger cloud is first voxel-downsampled: the voxel
    edge starts at ``voxel_size_m`` and grows by ``1.25 * sqrt(voxels / max_candidates)`` (points on
    surfaces: voxel count ~ 1 / edge^2) until few enough voxels remain. A cloud of fewer than
    ``num_points`` points is repeated in FPS order; an empty one is an error (the caller decides).
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if max_candidates < num_points:
        raise ValueError(f"max_candidates ({max_candidates}) must be >= num_points ({num_points})")
    if len(points) == 0:
        raise ValueError("the cropped point cloud is empty: nothing in the workspace is visible")
    candidates = np.arange(len(points))
    edge_m = voxel_size_m
    while len(candidates) > max_candidates:
        candidates = voxel_downsample_indices(points, edge_m)
        edge_m *= max(1.25 * math.sqrt(len(candidates) / max_candidates), 1.25)
    order = candidates[farthest_point_indices(points[candidates], num_points)]
    if len(order) < num_points:
        order = np.resize(order, num_points)  # repeats the FPS order cyclically
    return np.concatenate([points[order], colours[order]], axis=1).astype(np.float32)
