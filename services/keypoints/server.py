"""``homer.v1.KeypointService`` over the pointing backends (``homer_keypoints.locate``).

``Locate`` checks the request's size before anything is decoded, picks its ``backend`` among the
enabled ones (``""``: the server's default), asks it and back-projects its pixels to world-frame
points. Status codes: docs/services.md.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np
from homer.services.server import status_details, translate_errors
from homer_client import wire
from homer_client.v1 import keypoint_pb2, keypoint_pb2_grpc

from homer_keypoints.backends import BackendRegistry, BackendUnavailableError
from homer_keypoints.backproject import DEFAULT_MAX_DEPTH_M, DEFAULT_WINDOW_PX, NoValidDepthError
from homer_keypoints.locate import RequestLimits, check_request_size, frames_from_request, locate

SERVICE_NAME = keypoint_pb2.DESCRIPTOR.services_by_name["KeypointService"].full_name
DEFAULT_MAX_CONCURRENT = 4  # Locate calls answered at once; below homer.services.server's 8 handler threads


class KeypointServicer(keypoint_pb2_grpc.KeypointServiceServicer):
    """Serves ``Locate``, at most ``max_concurrent`` calls at once.

    A call beyond them is refused at once with ``RESOURCE_EXHAUSTED`` ("busy: ..."), before its
    frames are decoded, so that a handler thread (``--max-workers``, which must be larger) stays
    free for health checks. Backends are built lazily, once (``BackendRegistry``); color and oracle
    run in parallel, molmo serialises generation. ``inference_time_ms`` is the whole call's time.
    """

    def __init__(
        self,
        registry: BackendRegistry,
        default_backend: str,
        window_px: int = DEFAULT_WINDOW_PX,
        max_depth_m: float = DEFAULT_MAX_DEPTH_M,
        limits: RequestLimits | None = None,
        max_concurrent: int = DEFAULT_MAX_CONCURRENT,
    ) -> None:
        if default_backend not in registry.enabled:
            raise ValueError(f"default backend {default_backend!r} is not enabled ({', '.join(registry.enabled)})")
        if window_px < 1 or window_px % 2 == 0:
            raise ValueError(f"the depth window must be a positive odd number of pixels, got {window_px}")
        if not max_depth_m > 0:
            raise ValueError(f"max_depth_m must be positive, got {max_depth_m}")
        if max_concurrent < 1:
            raise ValueError(f"max_concurrent must be >= 1, got {max_concurrent}")
        self.registry = registry
        self.default_backend = default_backend
        self.window_px = window_px
        self.max_depth_m = max_depth_m
        self.limits = limits or RequestLimits()
        self.max_concurrent = max_concurrent
        self._slots = threading.BoundedSemaphore(max_concurrent)
        self._count_lock = threading.Lock()
        self._in_flight = 0
        self.refused_busy = 0  # calls refused because every slot was taken

    @property
    def in_flight(self) -> int:
        """Locate calls being answered now (admitted, not yet returned)."""
        return self._in_flight

    @translate_errors
    def Locate(self, request: keypoint_pb2.LocateRequest, context: grpc.ServicerContext) -> keypoint_pb2.LocateResponse:
        started = time.perf_counter()
        check_request_size(request, self.limits)
        name = request.backend or self.default_backend
        if name not in self.registry.enabled:
            raise ValueError(
                f"backend: unknown or disabled {wire.preview(name)}; available: {', '.join(self.registry.enabled)}"
            )
        if not self._slots.acquire(blocking=False):
            with self._count_lock:
                self.refused_busy += 1
            context.abort(
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"busy: {self.max_concurrent} Locate calls are being answered (server flag --max-concurrent); "
                f"retry shortly",
            )
        with self._count_lock:
            self._in_flight += 1
        try:
            return self._locate(request, name, started, context)
        finally:
            with self._count_lock:
                self._in_flight -= 1
            self._slots.release()

    def _locate(
        self, request: keypoint_pb2.LocateRequest, name: str, started: float, context: grpc.ServicerContext
    ) -> keypoint_pb2.LocateResponse:
        frames, segment_names = frames_from_request(request, self.limits)
        try:
            backend = self.registry.get(name)
            result = locate(backend, request.prompt, frames, segment_names, self.window_px, self.max_depth_m)
        except (BackendUnavailableError, NoValidDepthError) as exc:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, status_details(f"{name} backend: {exc}"))
        response = keypoint_pb2.LocateResponse(raw_answer=result.raw_answer, backend=name)
        for point in result.points:
            world = [] if point.point_world is None else np.asarray(point.point_world, dtype=np.float64).tolist()
            response.points.add(camera=point.camera, u=point.u, v=point.v, point_world=world)
        response.inference_time_ms = 1000.0 * (time.perf_counter() - started)
        return response


def add_to_server(servicer: KeypointServicer) -> tuple[Callable[[Any, grpc.Server], None], KeypointServicer]:
    """The ``(add_fn, servicer)`` pair ``homer.services.server.build_server`` takes."""
    return keypoint_pb2_grpc.add_KeypointServiceServicer_to_server, servicer
