"""Synthetic dense samples with the keys of ``DenseSamples``, for tests and benchmarks.

Each camera sees a grey background with a yellow square whose position encodes the direction
the actions move in (a constant world-frame delta of 1 cm per step in x, y along that direction);
the gripper stays open, and the mode is dense for the first half of the horizon, keypose after.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def dense_sample(
    rng: np.random.Generator, num_cameras: int = 3, image_hw: tuple[int, int] = (128, 128), horizon: int = 16
) -> dict[str, Any]:
    """One sample: ``images`` (num_cameras, H, W, 3) uint8, ``proprio`` (8,), ``actions`` (horizon, 7), ``modes``."""
    height, width = image_hw
    angle = rng.uniform(-np.pi, np.pi)
    images = np.full((num_cameras, height, width, 3), 90, dtype=np.uint8)
    row = int((0.5 + 0.35 * np.sin(angle)) * (height - 16))
    col = int((0.5 + 0.35 * np.cos(angle)) * (width - 16))
    images[:, row : row + 16, col : col + 16] = (230, 200, 40)
    actions = np.zeros((horizon, 7), dtype=np.float32)
    actions[:, 0] = 0.01 * np.cos(angle)
    actions[:, 1] = 0.01 * np.sin(angle)
    actions[:, 6] = 0.0
    modes = np.where(np.arange(horizon) < horizon // 2, 1, 0).astype(np.int64)
    proprio = np.array([0.5, 0.0, 0.8, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=np.float32)
    return {"images": images, "proprio": proprio, "actions": actions, "modes": modes}


def dense_samples(
    count: int, seed: int = 0, num_cameras: int = 3, image_hw: tuple[int, int] = (128, 128), horizon: int = 16
) -> list[dict[str, Any]]:
    """``count`` samples drawn from ``default_rng(seed)``."""
    rng = np.random.default_rng(seed)
    return [dense_sample(rng, num_cameras, image_hw, horizon) for _ in range(count)]
