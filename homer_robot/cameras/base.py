"""One camera interface: ``Camera.read() -> CameraFrame``, the frame's calibration and its age.

Frames carry OpenCV-convention intrinsics (x right, y down, z forward), depth in metres along the
optical axis and ``base_from_camera`` (4, 4) from a calibration file ``{"camera": name,
"base_from_camera": 4x4 list}`` (``homer_robot.calibration`` writes it); ``timestamp_s`` is the
``time.monotonic()`` of capture, so ``age_s(now)`` tells a stale frame from a fresh one.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from homer_keypoints.backproject import check_intrinsics


class CameraError(RuntimeError):
    """A camera could not be opened or read, or its calibration is unusable (the message says which)."""


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One capture: ``rgb`` (H, W, 3) uint8; ``depth_m`` (H, W) float32 metres or None (colour only);
    ``intrinsics`` (3, 3) pinhole K or None where unknown; ``base_from_camera`` / ``world_from_camera``
    (4, 4) or None; ``timestamp_s`` monotonic capture time; ``frame_index`` counts the camera's frames."""

    name: str
    rgb: np.ndarray
    depth_m: np.ndarray | None
    intrinsics: np.ndarray | None
    timestamp_s: float
    frame_index: int
    base_from_camera: np.ndarray | None = None
    world_from_camera: np.ndarray | None = None

    def __post_init__(self) -> None:
        rgb = self.rgb
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise CameraError(f"camera {self.name!r}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if self.depth_m is not None and (self.depth_m.dtype != np.float32 or self.depth_m.shape != rgb.shape[:2]):
            raise CameraError(
                f"camera {self.name!r}: depth_m must be float32 {rgb.shape[:2]} (aligned to rgb), "
                f"got {self.depth_m.shape} {self.depth_m.dtype}"
            )
        if self.intrinsics is not None:
            object.__setattr__(self, "intrinsics", as_intrinsics(self.intrinsics, f"camera {self.name!r}"))
        for field in ("base_from_camera", "world_from_camera"):
            value = getattr(self, field)
            if value is not None:
                object.__setattr__(self, field, as_transform(value, f"camera {self.name!r} {field}"))

    def age_s(self, now: float | None = None) -> float:
        """Seconds since capture, at ``now`` (``time.monotonic()`` by default)."""
        return (time.monotonic() if now is None else now) - self.timestamp_s

    def is_stale(self, max_age_s: float, now: float | None = None) -> bool:
        """True when the frame is older than ``max_age_s``."""
        return self.age_s(now) > max_age_s


@runtime_checkable
class Camera(Protocol):
    """A camera: ``read`` returns its latest frame (waiting at most ``timeout_s`` for a first one)."""

    name: str

    def read(self, timeout_s: float = 1.0) -> CameraFrame: ...

    def close(self) -> None: ...


def as_intrinsics(value: ArrayLike, what: str = "intrinsics") -> np.ndarray:
    """(3, 3) float64 pinhole K, checked (``CameraError`` naming ``what`` otherwise)."""
    try:
        return check_intrinsics(value, what)
    except (ValueError, TypeError) as error:
        raise CameraError(str(error)) from None


def as_transform(value: ArrayLike, what: str = "transform") -> np.ndarray:
    """(4, 4) float64 rigid transform: finite, bottom row [0, 0, 0, 1], orthonormal rotation (1e-3)."""
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError):
        raise CameraError(f"{what}: expected a 4x4 matrix of numbers, got {value!r:.80}") from None
    if matrix.shape != (4, 4):
        raise CameraError(f"{what}: expected a 4x4 matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise CameraError(f"{what}: must be finite")
    if not np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0]):
        raise CameraError(f"{what}: the bottom row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-3) or np.linalg.det(rotation) < 0:
        raise CameraError(f"{what}: the top-left 3x3 is not a rotation (R^T R != I or det < 0)")
    return matrix


def _read_json(path: str | Path, what: str) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CameraError(f"{what} file {path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CameraError(f"{what} file {path} is not readable JSON: {error}") from None


def load_base_from_camera(path: str | Path, camera: str | None = None) -> np.ndarray:
    """(4, 4) ``base_from_camera`` from a calibration JSON ``{"camera": name, "base_from_camera": 4x4}``.

    Other keys are ignored; with ``camera`` given, a file naming another camera is refused.
    """
    data = _read_json(path, "calibration")
    if not isinstance(data, dict) or "base_from_camera" not in data:
        raise CameraError(
            f"calibration file {path} has no 'base_from_camera' (expected {{'camera', 'base_from_camera'}})"
        )
    named = data.get("camera")
    if camera is not None and named is not None and named != camera:
        raise CameraError(f"calibration file {path} is for camera {named!r}, not {camera!r}")
    return as_transform(data["base_from_camera"], f"calibration file {path} base_from_camera")


def load_intrinsics(source: ArrayLike | str | Path) -> np.ndarray:
    """(3, 3) K from a matrix, or from a JSON file holding a 3x3 list or ``{"intrinsics": 3x3}``."""
    if isinstance(source, str | Path):
        data = _read_json(source, "intrinsics")
        if isinstance(data, dict):
            if "intrinsics" not in data:
                raise CameraError(f"intrinsics file {source} has no 'intrinsics' key (a 3x3 list)")
            data = data["intrinsics"]
        return as_intrinsics(data, f"intrinsics file {source}")
    return as_intrinsics(source)


class LatestFrame:
    """The newest frame of a reader thread, replaced on each capture (older frames are dropped).

    ``publish`` stamps and numbers a capture; ``fail`` records why the reader stopped; ``get``
    returns the newest frame, waiting at most ``timeout_s`` when none has arrived yet.
    """

    def __init__(self, name: str) -> None:
        self.name = name
        self._condition = threading.Condition()
        self._frame: CameraFrame | None = None
        self._error: str | None = None
        self._count = 0

    @property
    def count(self) -> int:
        """Frames published so far."""
        with self._condition:
            return self._count

    def publish(self, make_frame: Callable[[int, float], CameraFrame], timestamp_s: float | None = None) -> None:
        """Store ``make_frame(frame_index, timestamp_s)`` as the newest frame."""
        stamp = time.monotonic() if timestamp_s is None else timestamp_s
        with self._condition:
            index = self._count
        frame = make_frame(index, stamp)
        with self._condition:
            self._frame, self._count = frame, index + 1
            self._condition.notify_all()

    def fail(self, reason: str) -> None:
        with self._condition:
            self._error = reason
            self._condition.notify_all()

    def get(self, timeout_s: float) -> CameraFrame:
        """The newest frame; ``CameraError`` if none arrives within ``timeout_s`` (with the reader's failure)."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._condition:
            while self._frame is None:
                remaining = deadline - time.monotonic()
                if self._error is not None or remaining <= 0:
                    why = f": {self._error}" if self._error else ""
                    raise CameraError(f"camera {self.name!r} gave no frame within {timeout_s:g} s{why}")
                self._condition.wait(min(remaining, 0.1) if math.isfinite(remaining) else 0.1)
            return self._frame
