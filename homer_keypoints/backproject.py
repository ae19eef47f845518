"""A pixel and its depth to a 3D point in the world frame (OpenCV pinhole camera).

With ``K`` the 3x3 intrinsics and ``d`` the depth along the optical axis (metres) at pixel
``(u, v)`` (``u`` column, ``v`` row, integer = pixel centre)::

    x_camera = d * K^-1 [u, v, 1]^T          (camera frame: x right, y down, z forward)
    x_world  = world_from_camera @ [x_camera, 1]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

DEFAULT_WINDOW_PX = 7
DEFAULT_MAX_DEPTH_M = 10.0


class NoValidDepthError(LookupError):
    """No valid depth at or near a pixel (the server answers ``FAILED_PRECONDITION``)."""


@dataclass(frozen=True)
class BackProjection:
    """A back-projected pixel: the world point, the depth used and the pixel it came from."""

    point_world: NDArray[np.float64]  # (3,) metres, world frame
    depth_m: float
    depth_pixel: tuple[int, int]  # (row, column) whose depth was used


def check_intrinsics(intrinsics: ArrayLike, field: str = "intrinsics") -> NDArray[np.float64]:
    """``K`` as float64 after checking it is a finite pinhole matrix with bottom row [0, 0, 1]."""
    K = np.asarray(intrinsics, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{field}: expected a 3x3 pinhole matrix K, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{field}: must be finite")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"{field}: the bottom row of a pinhole K must be [0, 0, 1], got {K[2].tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{field}: focal lengths K[0,0], K[1,1] must be positive, got {K[0, 0]}, {K[1, 1]}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise ValueError(f"{field}: K must be upper triangular, got {K.tolist()}")
    return K


def valid_depth_mask(depth_m: NDArray[np.floating], max_depth_m: float = DEFAULT_MAX_DEPTH_M) -> NDArray[np.bool_]:
    """True where a depth is usable: finite, > 0 and <= ``max_depth_m``."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth_m) & (depth_m > 0) & (depth_m <= max_depth_m)


def camera_rays(u: ArrayLike, v: ArrayLike, intrinsics: ArrayLike) -> NDArray[np.float64]:
    """``K^-1 [u, v, 1]`` for arrays of pixels: (N, 3) camera-frame rays (z = 1 / K[2,2], i.e. 1).

    ``K`` is upper triangular (``check_intrinsics``), so this is back-substitution:
    ``z = 1 / K22``, ``y = (v - K12 z) / K11``, ``x = (u - K01 y - K02 z) / K00``.
    """
    K = check_intrinsics(intrinsics)
    u = np.asarray(u, np.float64).ravel()
    v = np.asarray(v, np.float64).ravel()
    z = 1.0 / K[2, 2]
    y = (v - K[1, 2] * z) / K[1, 1]
    x = (u - K[0, 1] * y - K[0, 2] * z) / K[0, 0]
    return np.stack([x, y, np.full_like(x, z)], axis=1)


def pixels_to_world(
    u: ArrayLike, v: ArrayLike, depth_m: ArrayLike, intrinsics: ArrayLike, world_from_camera: ArrayLike
) -> NDArray[np.float64]:
    """World points (N, 3) of pixels ``(u, v)`` at depths ``depth_m`` (all (N,) arrays):
    ``R (d K^-1 [u, v, 1]) + t`` with ``[R | t]`` the top rows of ``world_from_camera``."""
    rays = camera_rays(u, v, intrinsics)
    depth = np.asarray(depth_m, np.float64).ravel()
    T = np.asarray(world_from_camera, dtype=np.float64)
    camera = [rays[:, k] * depth for k in range(3)]
    return np.stack(
        [T[row, 0] * camera[0] + T[row, 1] * camera[1] + T[row, 2] * camera[2] + T[row, 3] for row in range(3)], axis=1
    )


def backproject_pixel(
    u: float,
    v: float,
    depth_m: NDArray[np.floating],
    intrinsics: ArrayLike,
    world_from_camera: ArrayLike,
    window_px: int = DEFAULT_WINDOW_PX,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
    camera: str = "camera",
) -> BackProjection:
    """The world point of pixel ``(u, v)``.

    The depth is the *nearest* pixel's (``round(u), round(v)``), not a bilinear blend: at an edge a
    blend of foreground and background is a point on neither surface. Where that pixel has no valid
    depth (0, negative, NaN, inf or beyond ``max_depth_m``), the nearest valid pixel in the
    ``window_px`` square around it is used (ties to the smaller depth, the nearer surface), the
    point placed on the ray through ``(u, v)`` at that depth.

    Raises ``ValueError`` for a pixel outside the image or an even/non-positive window, and
    ``NoValidDepthError`` (naming ``camera``) when no valid depth lies in the window.
    """
    if window_px < 1 or window_px % 2 == 0:
        raise ValueError(f"window_px must be a positive odd number, got {window_px}")
    height, width = depth_m.shape
    if not (np.isfinite(u) and np.isfinite(v) and -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5):
        raise ValueError(f"pixel (u={u}, v={v}) lies outside camera {camera!r}'s {width}x{height} image")
    column, row = int(np.clip(np.rint(u), 0, width - 1)), int(np.clip(np.rint(v), 0, height - 1))
    half = window_px // 2
    rows = slice(max(row - half, 0), min(row + half + 1, height))
    columns = slice(max(column - half, 0), min(column + half + 1, width))
    window = depth_m[rows, columns]
    valid = valid_depth_mask(window, max_depth_m)
    if not valid.any():
        raise NoValidDepthError(
            f"no valid depth within {window_px}x{window_px} px of (u={u:.1f}, v={v:.1f}) in camera {camera!r} "
            f"(depth there is 0, NaN, inf or beyond {max_depth_m:g} m)"
        )
    candidate_rows, candidate_columns = np.nonzero(valid)
    candidate_rows = candidate_rows + rows.start
    candidate_columns = candidate_columns + columns.start
    distance_sq = (candidate_rows - row) ** 2 + (candidate_columns - column) ** 2
    depths = depth_m[candidate_rows, candidate_columns].astype(np.float64)
    best = np.lexsort((depths, distance_sq))[0]
    depth = float(depths[best])
    point = pixels_to_world([u], [v], [depth], intrinsics, world_from_camera)[0]
    return BackProjection(point, depth, (int(candidate_rows[best]), int(candidate_columns[best])))
