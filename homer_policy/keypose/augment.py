"""Per-sample augmentations of keypose training data (numpy, world frame, metres).

A cloud is an (N, 6) float32 array: xyz (m) and rgb in [0, 1]. Every function takes an
explicit ``numpy.random.Generator`` so a batch is a pure function of its seed.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Cloud = NDArray[np.float32]


def subsample(cloud: Cloud, num_points: int, rng: np.random.Generator) -> Cloud:
    """``num_points`` random rows (without replacement; with replacement if the cloud is smaller)."""
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"a point cloud is (N, 6) xyz+rgb, got shape {cloud.shape}")
    if cloud.shape[0] == 0:
        raise ValueError("the point cloud is empty")
    replace = cloud.shape[0] < num_points
    index = rng.choice(cloud.shape[0], size=num_points, replace=replace)
    return cloud[index]


def random_translation(cube_side_m: float, rng: np.random.Generator) -> NDArray[np.float32]:
    """Shift (3,) uniform in ``[-a/2, a/2]^3``; apply the same shift to the cloud, the salient
    point, the target position and the end-effector position."""
    return rng.uniform(-0.5 * cube_side_m, 0.5 * cube_side_m, size=3).astype(np.float32)


def drop_rgb(cloud: Cloud) -> Cloud:
    """The cloud with its colour channels set to 0 (geometry only)."""
    out = cloud.copy()
    out[:, 3:6] = 0.0
    return out


def add_distractors(
    cloud: Cloud,
    salient_point_m: NDArray[np.floating],
    rng: np.random.Generator,
    max_clusters: int,
    cluster_points: int,
    cluster_radius_m: float,
    keep_out_m: float,
) -> Cloud:
    """Replace points by 1..``max_clusters`` blobs of ``cluster_points`` points each.

    A blob is centred uniformly in the cloud's bounding box but at least ``keep_out_m`` from
    the salient point (up to 20 tries, else skipped), its points are Gaussian around the centre
    (std ``cluster_radius_m / 2``) with one random colour. Only points farther than
    ``keep_out_m`` from the salient point are replaced, so the supervised region is untouched.
    """
    out = cloud.copy()
    xyz = out[:, :3]
    low, high = xyz.min(axis=0), xyz.max(axis=0)
    salient = np.asarray(salient_point_m, dtype=np.float32)
    replaceable = np.flatnonzero(np.linalg.norm(xyz - salient, axis=1) > keep_out_m)
    rng.shuffle(replaceable)
    cursor = 0
    for _ in range(int(rng.integers(1, max_clusters + 1))):
        if cursor + cluster_points > replaceable.size:
            break
        for _try in range(20):
            centre = rng.uniform(low, high).astype(np.float32)
            if np.linalg.norm(centre - salient) > keep_out_m + cluster_radius_m:
                break
        else:
            continue
        rows = replaceable[cursor : cursor + cluster_points]
        cursor += cluster_points
        out[rows, :3] = centre + rng.normal(0.0, 0.5 * cluster_radius_m, size=(rows.size, 3)).astype(np.float32)
        out[rows, 3:6] = rng.uniform(0.0, 1.0, size=3).astype(np.float32)
    return out


def surface_point_near(
    xyz_m: NDArray[np.floating], point_m: NDArray[np.floating], radius_m: float, rng: np.random.Generator
) -> NDArray[np.float32]:
    """One of the points of ``xyz_m`` (N, 3) within ``radius_m`` of ``point_m``, uniformly; ``point_m``
    itself if none is that close. For an object's annotated centre this is a point of the surface
    the cameras saw, like the one a keypoint model pointing at the object gives."""
    point = np.asarray(point_m, dtype=np.float32)
    near = np.flatnonzero(np.linalg.norm(np.asarray(xyz_m) - point, axis=1) <= radius_m)
    if near.size == 0:
        return point.copy()
    return np.asarray(xyz_m[int(rng.choice(near))], dtype=np.float32).copy()
