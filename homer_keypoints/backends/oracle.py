"""The ``oracle`` backend: point at the object the prompt names using the simulator's segmentation.

An upper bound for the pointing stage in simulation: the request carries one int32 H x W
segmentation per frame and ``segment_names`` ``{id: name}`` ("green_cube", "cabinet_handle", ...);
frames rank by the segment's visible pixel count.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np
from homer_client import wire

from homer_keypoints.backends import BackendOptions, Frame, FrameAnswer
from homer_keypoints.backproject import pixels_to_world, valid_depth_mask
from homer_keypoints.parsing import format_point_answer, object_phrase, pixel_to_percent

MAX_LISTED_NAMES = 50  # an answer with no match lists at most this many segment names
SYNONYMS: dict[str, str] = {"box": "cube", "block": "cube", "can": "cylinder", "cubes": "cube", "cylinders": "cylinder"}


def _words(text: str) -> list[str]:
    return [SYNONYMS.get(word, word) for word in re.findall(r"[a-z0-9]+", text.lower().replace("_", " "))]


def match_segment(phrase: str, segment_names: Mapping[int, str], pixel_counts: Mapping[int, int]) -> int | None:
    """The id whose name best matches ``phrase``, or None when no name shares a word with it.

    Words split on ``_`` and spaces ("box"/"block" count as "cube", "can" as "cylinder"); the most
    shared words win, ties go to more of the name matched, then more visible pixels: "red cube" ->
    ``red_cube`` over ``small_red_cube``, "handle" -> ``cabinet_handle``.
    """
    wanted = set(_words(phrase)) - {"the", "a", "an", "of"}
    best: tuple[int, float, int] | None = None
    best_id = None
    for segment_id, name in segment_names.items():
        words = set(_words(name))
        shared = len(wanted & words)
        if shared == 0:
            continue
        key = (shared, shared / len(words), pixel_counts.get(segment_id, 0))
        if best is None or key > best:
            best, best_id = key, segment_id
    return best_id


class OracleBackend:
    """Segmentation lookup. In each frame where the segment is visible its pixel is, with depth,
    the one whose 3D point is nearest the segment's 3D centroid (robust to perspective), without
    depth the one nearest the pixel centroid."""

    name = "oracle"

    def __init__(self, max_depth_m: float) -> None:
        self.max_depth_m = max_depth_m

    def answer(self, prompt: str, frames: Sequence[Frame], segment_names: Mapping[int, str]) -> list[FrameAnswer]:
        missing = [frame.name for frame in frames if frame.segmentation is None]
        if missing:
            raise ValueError(
                f"segmentation: the oracle backend needs one int32 HxW segmentation per frame; missing for {missing}"
            )
        if not segment_names:
            raise ValueError("segment_names: the oracle backend needs the names of the segmentation ids")
        phrase = object_phrase(prompt)
        counts: dict[int, int] = {}
        for frame in frames:
            assert frame.segmentation is not None
            ids, frame_counts = np.unique(frame.segmentation, return_counts=True)
            for segment_id, count in zip(ids.tolist(), frame_counts.tolist()):
                counts[segment_id] = counts.get(segment_id, 0) + count
        segment_id = match_segment(phrase, segment_names, counts)
        if segment_id is None:
            names = sorted(segment_names.values())
            listed = ", ".join(wire.preview(name, 60) for name in names[:MAX_LISTED_NAMES])
            more = f" and {len(names) - MAX_LISTED_NAMES} more" if len(names) > MAX_LISTED_NAMES else ""
            text = (
                f"There are none. (oracle backend: {wire.preview(phrase, 200)} matches no segment name; "
                f"names: {listed}{more})"
            )
            return [FrameAnswer(frame.name, text) for frame in frames]
        name = segment_names[segment_id]
        return [self._answer_frame(frame, segment_id, name) for frame in frames]

    def _answer_frame(self, frame: Frame, segment_id: int, name: str) -> FrameAnswer:
        assert frame.segmentation is not None
        rows, columns = np.nonzero(frame.segmentation == segment_id)
        if rows.size == 0:
            return FrameAnswer(frame.name, f"There are none. (oracle backend: {name} is not visible in this view)")
        chosen = None
        if frame.has_3d:
            assert frame.depth_m is not None
            depth = frame.depth_m[rows, columns]
            valid = valid_depth_mask(depth, self.max_depth_m)
            if valid.any():
                points = pixels_to_world(
                    columns[valid], rows[valid], depth[valid], frame.intrinsics, frame.world_from_camera
                )
                nearest = int(np.argmin(np.linalg.norm(points - points.mean(axis=0), axis=1)))
                chosen = (float(columns[valid][nearest]), float(rows[valid][nearest]))
        if chosen is None:
            nearest = int(np.argmin((rows - rows.mean()) ** 2 + (columns - columns.mean()) ** 2))
            chosen = (float(columns[nearest]), float(rows[nearest]))
        u, v = chosen
        text = format_point_answer(pixel_to_percent(u, frame.width), pixel_to_percent(v, frame.height), name)
        return FrameAnswer(frame.name, text, float(rows.size))


def create(options: BackendOptions) -> OracleBackend:
    return OracleBackend(options.max_depth_m)
