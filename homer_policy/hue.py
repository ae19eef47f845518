"""Hue rotation: turning colours about the grey axis of RGB space (a colour augmentation).

For an angle ``a`` the rotation about the unit grey axis ``k = (1, 1, 1) / sqrt(3)`` is
Rodrigues' ``R(a) = cos(a) I + sin(a) [k]_x + (1 - cos(a)) k k^T``. ``R k = k``, so greys stay
grey, and every colour keeps its distance from the grey axis (its saturation) and its mean
intensity; ``R(2 pi / 3)`` takes pure red to pure green, and green to blue. Both policies use
it: the dense policy on camera images, HoMeR-Cond's keypose policy on the cloud's colours.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

GREY_AXIS = np.full(3, 3.0**-0.5)


def hue_rotation_matrices(angles_rad: ArrayLike) -> NDArray[np.float64]:
    """(N, 3, 3) rotations ``R(a)`` of RGB space for the (N,) angles (rad); applied as ``rgb' = R rgb``."""
    angles = np.asarray(angles_rad, dtype=np.float64).reshape(-1)
    k = GREY_AXIS
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    cos, sin = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    return cos * np.eye(3) + sin * cross + (1.0 - cos) * np.outer(k, k)


def rotate_rgb(rgb: NDArray[np.floating], angle_rad: float) -> NDArray[np.float32]:
    """Colours (..., 3) in [0, 1] turned by ``angle_rad`` about the grey axis, clipped to [0, 1]."""
    rotation = hue_rotation_matrices([angle_rad])[0]
    return np.clip(np.asarray(rgb, dtype=np.float64) @ rotation.T, 0.0, 1.0).astype(np.float32)
