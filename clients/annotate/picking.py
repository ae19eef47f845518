"""From a click to a cloud point, and from a world point to a pixel.

A click in the 3D view is a ray ``o + s d`` (world, ``|d| = 1``, ``s >= 0``). The picked point is
the cloud point nearest to the ray: among the points within ``radius_m`` of it the one nearest
along the ray (the surface the person sees), else the one at the least distance
``|p - o - max(0, d·(p - o)) d|``.

Cameras use OpenCV axes (x right, y down, z forward; ``clients/sim/cameras.py``): a world point
``p`` is ``p_c = camera_from_world p`` and its pixel ``(u, v) = (fx x_c / z_c + cx, fy y_c / z_c + cy)``.
"""

from __future__ import annotations

import numpy as np


def nearest_point_to_ray(
    points_world: np.ndarray, origin_world: np.ndarray, direction_world: np.ndarray, radius_m: float = 0.01
) -> int:
    """Index of the picked point of ``points_world`` (N, 3) for the ray (module doc)."""
    points = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] == 0:
        raise ValueError("the cloud is empty: nothing to pick")
    origin = np.asarray(origin_world, dtype=np.float64).reshape(3)
    direction = np.asarray(direction_world, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(direction)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"the ray direction must be a non-zero vector, got {direction}")
    direction = direction / norm
    along = np.maximum((points - origin) @ direction, 0.0)
    distance = np.linalg.norm(points - origin - along[:, None] * direction, axis=1)
    near = np.flatnonzero(distance <= radius_m)
    if near.size:
        return int(near[np.argmin(along[near])])
    return int(np.argmin(distance))


def project_to_pixel(
    point_world: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray
) -> tuple[float, float] | None:
    """Pixel ``(u, v)`` of ``point_world`` (3,) in a camera (OpenCV axes), ``None`` if behind it."""
    point = np.append(np.asarray(point_world, dtype=np.float64).reshape(3), 1.0)
    x, y, z = (np.linalg.inv(np.asarray(world_from_camera, dtype=np.float64)) @ point)[:3]
    if not z > 1e-6:
        return None
    K = np.asarray(intrinsics, dtype=np.float64)
    return float(K[0, 0] * x / z + K[0, 2]), float(K[1, 1] * y / z + K[1, 2])
