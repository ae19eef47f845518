"""``Locate`` end to end: request frames -> backend answers -> pixels -> world points.

``check_request_size`` and ``frames_from_request`` validate a request (every problem a
``ValueError`` naming the field), ``locate`` asks the backend, parses its MolMo-format answers
(``parsing``) and back-projects each pixel (``backproject``); the same for every backend.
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
    """``ValueError`` naming the limit a request exceeds; reads only lengths and headers.

    Limits: ``max_frames`` frames, ``max_pixels`` RGB pixels in all (from the ``Image`` headers;
    ``wire.image_to_numpy`` then checks each PNG/JPEG against its header before decoding), the
    prompt and name lengths of ``homer_client.vocabulary``, at most one segmentation per frame and
    ``max_segment_names`` names. A request then decodes to at most ``max_pixels x (3 + 4 + 4)``
    bytes (RGB, float32 depth, int32 segmentation) plus its floats.
    """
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
    """Validated frames and segment names of a request (``ValueError`` naming what is wrong).

    A prompt, at least one frame, unique camera names, each frame decoded by
    ``wire.camera_frame_to_dict``; a frame carries 3D with *all* of depth, intrinsics and
    world_from_camera or *none* (pixels only). Oracle segmentations (integer H x W, one per frame)
    are attached when given.
    """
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
    """Ask ``backend``, parse its answers and back-project.

    Answers rank by score (stable); each is parsed into pixels of *its* frame (a Molmo2 image index
    is ignored: one image is asked at a time). A frame without 3D yields pixels with no world point;
    a pixel with no valid depth near it raises ``NoValidDepthError`` for the whole request rather
    than hide the model's best point. ``raw_answer`` is the answer verbatim for one frame, else one
    ``[camera] answer`` line per frame in rank order.
    """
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
