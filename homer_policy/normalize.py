"""Normalisation statistics, fitted on a dataset and stored in a checkpoint's ``config.json``.

Both normalisers are affine, ``x_n = x * scale + offset``, so the same two arrays serve numpy
(data, inference) and torch (the training step). :class:`PointNormalizer` is isotropic for world
positions (one ``scale_m``, so distances keep their ratios); :class:`RangeNormalizer` maps each
dimension's [low, high] to [-1, 1] (Diffusion Policy's limits normaliser).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class PointNormalizer:
    """``p_n = (p - center_m) / scale_m`` for world-frame positions (metres); an offset in metres is
    ``offset_n * scale_m``."""

    center_m: tuple[float, float, float]
    scale_m: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale_m) and self.scale_m > 0):
            raise ValueError(f"scale_m must be a positive finite number, got {self.scale_m}")

    @classmethod
    def fit(cls, xyz_m: ArrayLike, percentile: float = 1.0) -> PointNormalizer:
        """Centre of the robust bounding box (``percentile`` .. ``100 - percentile``) of the
        (M, 3) points and half its largest side as the scale."""
        xyz = np.asarray(xyz_m, dtype=np.float64).reshape(-1, 3)
        if xyz.shape[0] == 0:
            raise ValueError("cannot fit a point normaliser on zero points")
        low = np.percentile(xyz, percentile, axis=0)
        high = np.percentile(xyz, 100.0 - percentile, axis=0)
        center = 0.5 * (low + high)
        scale = max(float(np.max(high - low)) * 0.5, 1e-3)
        return cls(center_m=(float(center[0]), float(center[1]), float(center[2])), scale_m=scale)

    def normalize(self, xyz_m: NDArray[np.floating]) -> NDArray[np.float32]:
        return ((np.asarray(xyz_m, dtype=np.float32) - np.asarray(self.center_m, np.float32)) / self.scale_m).astype(
            np.float32
        )

    def denormalize(self, xyz_n: NDArray[np.floating]) -> NDArray[np.float64]:
        return np.asarray(xyz_n, dtype=np.float64) * self.scale_m + np.asarray(self.center_m)

    def to_json(self) -> dict[str, Any]:
        return {"center_m": list(self.center_m), "scale_m": self.scale_m}

    @classmethod
    def from_json(cls, values: dict[str, Any]) -> PointNormalizer:
        center = [float(v) for v in values["center_m"]]
        if len(center) != 3:
            raise ValueError("center_m must have 3 values")
        return cls(center_m=(center[0], center[1], center[2]), scale_m=float(values["scale_m"]))


@dataclass(frozen=True)
class RangeNormalizer:
    """Per-dimension ``x_n = 2 (x - (low + high) / 2) / max(high - low, min_range)``."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    min_range: float = 1e-4

    def __post_init__(self) -> None:
        if len(self.low) != len(self.high):
            raise ValueError("low and high must have the same length")
        if any(h < lo for lo, h in zip(self.low, self.high)):
            raise ValueError("every high must be >= its low")

    @classmethod
    def fit(cls, values: ArrayLike) -> RangeNormalizer:
        """Min and max over the leading axes of ``values`` (..., D)."""
        x = np.asarray(values, dtype=np.float64)
        x = x.reshape(-1, x.shape[-1])
        if x.shape[0] == 0:
            raise ValueError("cannot fit a range normaliser on zero samples")
        return cls(low=tuple(float(v) for v in x.min(axis=0)), high=tuple(float(v) for v in x.max(axis=0)))

    @property
    def scale(self) -> NDArray[np.float32]:
        span = np.asarray(self.high) - np.asarray(self.low)
        return (2.0 / np.maximum(span, self.min_range)).astype(np.float32)

    @property
    def offset(self) -> NDArray[np.float32]:
        centre = 0.5 * (np.asarray(self.low) + np.asarray(self.high))
        return (-centre * self.scale).astype(np.float32)

    def normalize(self, x: NDArray[np.floating]) -> NDArray[np.float32]:
        return (np.asarray(x, dtype=np.float32) * self.scale + self.offset).astype(np.float32)

    def denormalize(self, x_n: NDArray[np.floating]) -> NDArray[np.float64]:
        return (np.asarray(x_n, dtype=np.float64) - self.offset) / self.scale

    def to_json(self) -> dict[str, Any]:
        return {"low": list(self.low), "high": list(self.high), "min_range": self.min_range}

    @classmethod
    def from_json(cls, values: dict[str, Any]) -> RangeNormalizer:
        return cls(
            low=tuple(float(v) for v in values["low"]),
            high=tuple(float(v) for v in values["high"]),
            min_range=float(values.get("min_range", 1e-4)),
        )
