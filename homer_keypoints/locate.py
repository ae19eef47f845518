"""``Locate`` end to end: request frames -> backend answers -> pixels -> world points.

Steps (the same for every backend):

0. ``check_request_size`` refuses, before anything is decoded, a request over the server's limits
   (``RequestLimits``): more than ``max_frames`` frames, more than ``max_pixels`` RGB pixels in all
   (``sum of width x height`` of the frames' ``Image`` headers -- ``homer_client.wire.image_to_numpy``
   then checks each PNG/JPEG's declared size against its header before decoding it), a prompt
   over ``homer_client.vocabulary.MAX_PROMPT_CHARS`` characters, a backend or camera name over
   ``homer_client.vocabulary.MAX_NAME_CHARS``, more segmentations than frames, or more than
   ``max_segment_names`` segment names. A request's decoded size is then at most
   ``max_pixels x (3 + 4 + 4)`` bytes (RGB, float32 depth, int32 segmentation) plus its floats.
1. ``frames_from_request`` validates the request: a prompt, at least one frame, unique
   camera names, every frame decoded by ``homer_client.wire.camera_frame_to_dict`` (rgb/depth shape
   match, finite positive-focal K, rigid ``world_from_camera``); a frame carries 3D with *all*
   of depth, intrinsics and world_from_camera, or *none* of them (pixels only) -- a partial set
   is refused. Oracle segmentations (one per frame, integer H x W matching the frame) are
   attached when given. Every problem is a ``ValueError`` naming the field.
2. The backend answers per frame in MolMo's text format; answers are ranked by score (stable,
   so equal scores keep the backend's order).
3. ``parsing.parse_answer`` turns each answer into pixels of *that* frame (a Molmo2 answer's
   image index is ignored: one image is asked at a time).
4. ``backproject.backproject_pixel`` gives each pixel's world point in frames with 3D. A frame
   without 3D yields the pixel with no world point. A pixel with no valid depth near it raises
   ``NoValidDepthError`` for the whole request (``FAILED_PRECONDITION``): silently dropping the
   model's best point, or returning a pixel-only point from a frame that has depth, would hide
   a failure from the caller.

``raw_answer`` is the answer verbatim when one frame answered, else one line per frame,
``[camera] answer``, in rank order. The result is the client's type
(``homer_client.vocabulary.LocateResult``), with the backend's name and the call's compute time.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from homer_client import wire
from homer_client.v1 import keypoint_pb2
from homer_client.vocabulary import Keypoint, LocateResult

from homer_keypoints.backends import Backend, Frame
from homer_keypoints.backproject import DEFAULT_MAX_DEPTH_M, DEFAULT_WINDOW_PX, backproject_pixel, check_intrinsics
from homer_keypoints.parsing import parse_answer

DEFAULT_MAX_FRAMES = 8
DEFAULT_MAX_PIXELS = 4 * 1280 * 720  # four 1280x720 frames, or twelve 640x480 ones
DEFAULT_MAX_SEGMENT_NAMES = 1024  # a simulated scene names tens of objects


@dataclass(frozen=True)
class RequestLimits:
    """How much one ``Locate`` may ask for (server flags ``--max-frames`` and ``--max-pixels``)."""

    max_frames: int = DEFAULT_MAX_FRAMES
    max_pixels: int = DEFAULT_MAX_PIXELS
    max_segment_names: int = DEFAULT_MAX_SEGMENT_NAMES

    def __post_init__(self) -> None:
        for name in ("max_frames", "max_pixels", "max_segment_names"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def check_request_size(request: keypoint_pb2.LocateRequest, limits: RequestLimits) -> None:
    """``ValueError`` naming the limit a request exceeds; reads only lengths and headers."""
    wire.check_prompt(request.prompt)
    wire.check_text(request.backend, "backend")
    count = len(request.frames)
    if count > limits.max_frames:
        raise ValueError(f"frames: at most {limits.max_frames} per request (server flag --max-frames), got {count}")
    if len(request.segmentation) > count:
        raise ValueError(f"segmentation: expected one per frame ({count}), got {len(request.segmentation)}")
    if len(request.segment_names) > limits.max_segment_names:
        raise ValueError(
            f"segment_names: at most {limits.max_segment_names} per request, got {len(request.segment_names)}"
        )
    for index, frame in enumerate(request.frames):
        wire.check_text(frame.name, f"frames[{index}].name")
    pixels = sum(max(frame.rgb.width, 0) * max(frame.rgb.height, 0) for frame in request.frames)
    if pixels > limits.max_pixels:
        sizes = ", ".join(f"{frame.rgb.height}x{frame.rgb.width}" for frame in request.frames)
        raise ValueError(
            f"frames: {pixels} pixels in all ({sizes}), more than the {limits.max_pixels} a request may hold "
            f"(server flag --max-pixels); send fewer or smaller frames"
        )
    for segment_id, name in request.segment_names.items():
        wire.check_text(name, f"segment_names[{segment_id}]")


def frames_from_request(
    request: keypoint_pb2.LocateRequest, limits: RequestLimits | None = None
) -> tuple[list[Frame], dict[int, str]]:
    """Validated frames and segment names of a request (``ValueError`` naming what is wrong)."""
    check_request_size(request, limits or RequestLimits())
    if not request.prompt.strip():
        raise ValueError("prompt: must name what to point at, e.g. 'red cube'")
    if len(request.frames) == 0:
        raise ValueError("frames: at least one camera frame is needed")
    if request.segmentation and len(request.segmentation) != len(request.frames):
        raise ValueError(
            f"segmentation: expected one per frame ({len(request.frames)}), got {len(request.segmentation)}"
        )
    frames: list[Frame] = []
    seen: set[str] = set()
    for index, message in enumerate(request.frames):
        field = f"frames[{index}]"
        arrays = wire.camera_frame_to_dict(message, field)
        name = arrays["name"]
        if name in seen:
            raise ValueError(f"{field}.name: camera {wire.preview(name)} appears twice")
        seen.add(name)
        calibration = {key: arrays[key] is not None for key in ("depth", "intrinsics", "world_from_camera")}
        if any(calibration.values()) and not all(calibration.values()):
            missing = [key for key, present in calibration.items() if not present]
            raise ValueError(
                f"{field} ({wire.preview(name)}): 3D needs depth, intrinsics and world_from_camera together; missing {missing} "
                f"(send none of them for pixels only)"
            )
        intrinsics = arrays["intrinsics"]
        if intrinsics is not None:
            intrinsics = check_intrinsics(intrinsics, f"{field}.intrinsics")
        segmentation = None
        if request.segmentation:
            segmentation = wire.tensor_to_numpy(request.segmentation[index], f"segmentation[{index}]")
            if segmentation.dtype.kind not in "iu":
                raise ValueError(
                    f"segmentation[{index}]: expected integer object ids (int32), got {segmentation.dtype}"
                )
            if segmentation.shape != arrays["rgb"].shape[:2]:
                raise ValueError(
                    f"segmentation[{index}]: expected frame {wire.preview(name)}'s height x width {arrays['rgb'].shape[:2]}, "
                    f"got shape {segmentation.shape}"
                )
            segmentation = segmentation.astype(np.int32)
        frames.append(
            Frame(name, arrays["rgb"], arrays["depth"], intrinsics, arrays["world_from_camera"], segmentation)
        )
    return frames, dict(request.segment_names)


def locate(
    backend: Backend,
    prompt: str,
    frames: Sequence[Frame],
    segment_names: Mapping[int, str] | None = None,
    window_px: int = DEFAULT_WINDOW_PX,
    max_depth_m: float = DEFAULT_MAX_DEPTH_M,
) -> LocateResult:
    """Ask ``backend``, parse its answers and back-project (see the module docstring)."""
    started = time.perf_counter()
    by_name = {frame.name: frame for frame in frames}
    answers = backend.answer(prompt, frames, segment_names or {})
    ranked = sorted(answers, key=lambda answer: -answer.score)
    points: list[Keypoint] = []
    for answer in ranked:
        frame = by_name[answer.camera]
        for parsed in parse_answer(answer.text):
            u, v = parsed.to_pixel(frame.width, frame.height)
            point_world = None
            if frame.has_3d:
                assert frame.depth_m is not None
                point_world = backproject_pixel(
                    u, v, frame.depth_m, frame.intrinsics, frame.world_from_camera, window_px, max_depth_m, frame.name
                ).point_world
            points.append(Keypoint(frame.name, u, v, point_world))
    if len(ranked) == 1:
        raw = ranked[0].text
    else:
        raw = "\n".join(f"[{answer.camera}] {answer.text}" for answer in ranked)
    return LocateResult(tuple(points), raw, backend.name, 1e3 * (time.perf_counter() - started))
