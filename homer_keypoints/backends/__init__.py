"""Pointing backends and their registry.

A backend answers a prompt about camera frames as MolMo does, with ``<point .../>`` tags in
normalised image coordinates per frame; parsing and back-projection are shared (``locate``).
``color`` segments by HSV colour (no weights), ``molmo`` runs Molmo-7B-D (optional extra
``molmo``), ``oracle`` reads the simulator's segmentation (an upper bound).
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from homer_client import wire
from numpy.typing import NDArray

from homer_keypoints.backproject import DEFAULT_MAX_DEPTH_M

BACKEND_NAMES: tuple[str, ...] = ("color", "molmo", "oracle")
_MODULES: dict[str, str] = {name: f"homer_keypoints.backends.{name}" for name in BACKEND_NAMES}


class BackendUnavailableError(RuntimeError):
    """A backend cannot run here (missing package, weights or device); the message says how to fix it."""


@dataclass(frozen=True)
class Frame:
    """One validated camera view. 3D needs all of depth, intrinsics and world_from_camera."""

    name: str
    rgb: NDArray[np.uint8]  # H x W x 3
    depth_m: NDArray[np.float32] | None = None  # H x W, metres along the optical axis
    intrinsics: NDArray[np.float64] | None = None  # 3 x 3 K
    world_from_camera: NDArray[np.float64] | None = None  # 4 x 4, OpenCV camera axes
    segmentation: NDArray[np.int32] | None = None  # H x W object ids (oracle only)

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def has_3d(self) -> bool:
        return self.depth_m is not None and self.intrinsics is not None and self.world_from_camera is not None


@dataclass(frozen=True)
class FrameAnswer:
    """A backend's answer about one frame: MolMo-format ``text``; ``score`` ranks frames (higher first)."""

    camera: str
    text: str
    score: float = 0.0


@dataclass(frozen=True)
class BackendOptions:
    """What the server's flags say about the backends."""

    molmo_model: str = "allenai/Molmo-7B-D-0924"
    device: str = "auto"  # "auto" | "cuda" | "cpu"
    molmo_camera: str = "base"  # "base" | "all" | a camera name
    max_depth_m: float = DEFAULT_MAX_DEPTH_M
    allow_download: bool = False  # let the molmo backend fetch weights from the Hugging Face hub


class Backend(Protocol):
    """What a pointing backend provides."""

    name: str

    def answer(self, prompt: str, frames: Sequence[Frame], segment_names: Mapping[int, str]) -> list[FrameAnswer]:
        """Answers for the frames it looked at (any order; the pipeline sorts by score, stably).

        Raises ``ValueError`` for input this backend cannot use (``INVALID_ARGUMENT``).
        """
        ...


def build_backend(name: str, options: BackendOptions) -> Backend:
    """A new backend ``name`` (imports its module only now)."""
    if name not in _MODULES:
        raise ValueError(f"backend: unknown {wire.preview(name)}; known backends: {', '.join(BACKEND_NAMES)}")
    module = importlib.import_module(_MODULES[name])
    return module.create(options)  # type: ignore[no-any-return]


class BackendRegistry:
    """The enabled backends, each built once on first use (thread-safe).

    A backend that cannot be built raises ``BackendUnavailableError`` (the server answers
    ``FAILED_PRECONDITION`` with how to install or run it), now and on every later call. Building
    downloads nothing unless ``BackendOptions.allow_download``: a missing model fails at once
    rather than after the hub's retries.
    """

    def __init__(self, enabled: Sequence[str], options: BackendOptions | None = None) -> None:
        unknown = [name for name in enabled if name not in BACKEND_NAMES]
        if unknown:
            quoted = ", ".join(wire.preview(name) for name in unknown[:4])
            raise ValueError(f"unknown backend(s) {quoted}; known backends: {', '.join(BACKEND_NAMES)}")
        if not enabled:
            raise ValueError("enable at least one backend")
        self.enabled: tuple[str, ...] = tuple(dict.fromkeys(enabled))
        self.options = options or BackendOptions()
        self._built: dict[str, Backend] = {}
        self._failed: dict[str, str] = {}
        self._lock = threading.Lock()

    def get(self, name: str) -> Backend:
        """The backend ``name``; ``ValueError`` if it is not enabled, ``BackendUnavailableError``
        if it cannot be built (then and on every later call)."""
        if name not in self.enabled:
            raise ValueError(f"backend: unknown or disabled {wire.preview(name)}; available: {', '.join(self.enabled)}")
        with self._lock:
            if name in self._built:
                return self._built[name]
            if name in self._failed:
                raise BackendUnavailableError(self._failed[name])
            try:
                backend = build_backend(name, self.options)
            except BackendUnavailableError as exc:
                self._failed[name] = str(exc)
                raise
            self._built[name] = backend
            return backend
