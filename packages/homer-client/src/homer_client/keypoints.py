"""Robot-side client of ``homer.v1.KeypointService`` (numpy, grpcio, protobuf and pillow only).

with KeypointClient("127.0.0.1:50062") as keypoints:
    result = keypoints.locate("red cube", [
        {"name": "base1", "rgb": rgb, "depth": depth_m, "intrinsics": K, "world_from_camera": T},
    ])
    best = result.points[0].point_world   # (3,) metres, world frame (None: frame had no depth)
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import grpc
import numpy as np
from numpy.typing import ArrayLike, NDArray

from homer_client import wire
from homer_client.channel import ServiceClient, ServiceError
from homer_client.v1 import keypoint_pb2, keypoint_pb2_grpc
from homer_client.vocabulary import Keypoint, LocateResult, ObsKey

BUSY_PREFIX = "busy:"  # how a keypoint server's RESOURCE_EXHAUSTED for a full house begins
LOCATE_CAMERAS: tuple[str, ...] = ("base1", "base2")
"""The cameras a salient point is located in: the two fixed base cameras (the wrist camera's
view of the object changes with every reach)."""


def observation_frames(obs: Mapping[str, Any], cameras: Sequence[str] = LOCATE_CAMERAS) -> list[dict[str, Any]]:
    """Frames of ``cameras`` from an observation (or a recorded step) holding per-camera dicts
    ``rgb``, ``depth``, ``intrinsics`` and ``world_from_camera``."""
    return [
        {
            "name": cam,
            "rgb": obs[ObsKey.RGB][cam],
            "depth": obs[ObsKey.DEPTH][cam],
            "intrinsics": obs[ObsKey.INTRINSICS][cam],
            "world_from_camera": obs[ObsKey.WORLD_FROM_CAMERA][cam],
        }
        for cam in cameras
    ]


def first_point_world(points: Sequence[Any]) -> NDArray[np.float64] | None:
    """The world point of the best located point that has one (``None`` if none has)."""
    for point in points:
        if point.point_world is not None:
            return np.asarray(point.point_world, dtype=np.float64)
    return None


def build_request(
    prompt: str,
    frames: Sequence[Mapping[str, Any]],
    backend: str = "",
    segmentation: Sequence[ArrayLike] | None = None,
    segment_names: Mapping[int, str] | None = None,
    image_format: str = "png",
) -> keypoint_pb2.LocateRequest:
    """The ``LocateRequest`` of the arguments of ``KeypointClient.locate`` (``ValueError`` if malformed)."""
    request = keypoint_pb2.LocateRequest(prompt=prompt, backend=backend)
    for index, frame in enumerate(frames):
        unknown = set(frame) - {"name", "rgb", "depth", "intrinsics", "world_from_camera"}
        if unknown:
            raise ValueError(f"frames[{index}]: unknown keys {sorted(unknown)}")
        if "name" not in frame or "rgb" not in frame:
            raise ValueError(f"frames[{index}]: needs 'name' and 'rgb'")
        request.frames.append(
            wire.camera_frame_from_arrays(
                frame["name"],
                frame["rgb"],
                frame.get("depth"),
                frame.get("intrinsics"),
                frame.get("world_from_camera"),
                image_format=image_format,
                field=f"frames[{index}]",
            )
        )
    for index, ids in enumerate(segmentation or ()):
        request.segmentation.append(wire.numpy_to_tensor(np.asarray(ids, dtype=np.int32), f"segmentation[{index}]"))
    for segment_id, name in (segment_names or {}).items():
        request.segment_names[int(segment_id)] = str(name)
    return request


class KeypointClient(ServiceClient):
    """A connection to one keypoint server; close it (or use ``with``) when done.

    ``Locate`` is stateless, so besides ``UNAVAILABLE`` a busy server's ``RESOURCE_EXHAUSTED``
    ("busy: ...", refused before any work) is retried too, with back-off until ``retry_deadline_s``.
    """

    service = "keypoint"
    stub_class = keypoint_pb2_grpc.KeypointServiceStub
    default_timeout_s = 30.0

    def locate_request(self, request: keypoint_pb2.LocateRequest) -> LocateResult:
        """Send a prepared request, retrying ``UNAVAILABLE`` and "busy"."""
        give_up_at = time.monotonic() + self.retry_deadline_s
        delay_s = 0.05
        while True:
            try:
                reply: keypoint_pb2.LocateResponse = self._call(self._stub.Locate, request, "Locate")
                break
            except ServiceError as exc:
                busy = exc.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and exc.details().startswith(BUSY_PREFIX)
                remaining_s = give_up_at - time.monotonic()
                if not busy or remaining_s <= 0:
                    raise
                time.sleep(min(delay_s, remaining_s))
                delay_s = min(delay_s * 2, 1.0)
        points = tuple(
            Keypoint(p.camera, p.u, p.v, np.array(p.point_world, dtype=np.float64) if len(p.point_world) else None)
            for p in reply.points
        )
        return LocateResult(points, reply.raw_answer, reply.backend, reply.inference_time_ms)

    def locate(
        self,
        prompt: str,
        frames: Sequence[Mapping[str, Any]],
        backend: str = "",
        segmentation: Sequence[ArrayLike] | None = None,
        segment_names: Mapping[int, str] | None = None,
        image_format: str = "png",
    ) -> LocateResult:
        """Points the server's backend names for ``prompt`` in ``frames``.

        A frame is a dict with ``name`` and ``rgb`` (uint8 H x W x 3) and, for 3D points, all of
        ``depth`` (float32 H x W, metres along the optical axis), ``intrinsics`` (3 x 3 K) and
        ``world_from_camera`` (4 x 4, OpenCV camera axes); images travel as ``image_format`` (png
        lossless, jpeg smaller, raw fastest). ``segmentation`` / ``segment_names``: only for the
        ``oracle`` backend (one int32 H x W id image per frame, in order, and ``{id: name}``).
        """
        return self.locate_request(build_request(prompt, frames, backend, segmentation, segment_names, image_format))
