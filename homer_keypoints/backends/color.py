"""The ``color`` backend: point at the best blob of the colour a prompt names (no weights).

Per frame: the prompt's colour words pick HSV regions (``COLORS``, ``colormask``), the mask's
connected components are the blobs (``find_blobs``), shape and size words weight the choice among
them (``blob_score``), and the chosen blob's centroid is answered as MolMo would, so the rest of
the pipeline is every backend's. Frames rank by blob score; no colour word, or none found, answers
with no point and says why.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from homer_client import wire
from numpy.typing import NDArray

from homer_keypoints.backends import BackendOptions, Frame, FrameAnswer
from homer_keypoints.backends.colormask import ColorRegion, color_mask
from homer_keypoints.backends.regions import (
    Regions,
    close_3x3,
    group_percentiles,
    measure_regions,
    principal_spread,
    spaced_subset,
)
from homer_keypoints.backproject import pixels_to_world, valid_depth_mask
from homer_keypoints.parsing import format_point_answer, object_phrase, pixel_to_percent

MIN_BLOB_PIXELS = 4
MIN_BLOB_FRACTION = 1e-4
# A blob's 3D extent is measured on at most MAX_EXTENT_POINTS evenly spaced pixels, and a frame's
# blobs on about EXTENT_POINTS_PER_FRAME together (but never fewer than MIN_EXTENT_POINTS a blob).
MAX_EXTENT_POINTS = 4096
EXTENT_POINTS_PER_FRAME = 1 << 15
MIN_EXTENT_POINTS = 16


_PURPLE = ColorRegion(((262.0, 338.0),))
COLORS: dict[str, ColorRegion] = {
    "red": ColorRegion(((338.0, 360.0), (0.0, 14.0))),
    "orange": ColorRegion(((14.0, 40.0),), value=(0.45, 1.0)),
    "brown": ColorRegion(((8.0, 42.0),), saturation=(0.3, 1.0), value=(0.12, 0.6)),
    "yellow": ColorRegion(((40.0, 70.0),)),
    "green": ColorRegion(((70.0, 165.0),), saturation=(0.3, 1.0)),
    "cyan": ColorRegion(((165.0, 195.0),)),
    "blue": ColorRegion(((195.0, 262.0),)),
    "magenta": _PURPLE,
    "pink": ColorRegion(((290.0, 350.0),), saturation=(0.2, 1.0), value=(0.4, 1.0)),
    "purple": _PURPLE,
    "violet": _PURPLE,
    "white": ColorRegion((), saturation=(0.0, 0.2), value=(0.72, 1.0)),
    "gray": ColorRegion((), saturation=(0.0, 0.18), value=(0.25, 0.72)),
    "black": ColorRegion((), saturation=(0.0, 1.0), value=(0.0, 0.2)),
}
COLOR_ALIASES: dict[str, str] = {"grey": "gray", "silver": "gray", "teal": "cyan", "turquoise": "cyan"}
CUBE_WORDS = frozenset({"cube", "cubes", "box", "boxes", "block", "blocks"})
CYLINDER_WORDS = frozenset({"cylinder", "cylinders", "can", "cans", "disc", "disk", "puck", "tube"})
SMALL_WORDS = frozenset({"small", "smaller", "smallest", "little", "tiny", "mini"})
LARGE_WORDS = frozenset({"big", "bigger", "biggest", "large", "larger", "largest", "huge"})


@dataclass(frozen=True)
class ColorQuery:
    """What a prompt asks for: colours, and optional shape ("cube"/"cylinder") and size words.

    Chromatic colours are hue intervals with a minimum saturation and value, so that shading and
    mild highlights keep an object's pixels; white / grey / black go by saturation and value alone.
    Several colour words ("red or orange") take the union.
    """

    phrase: str
    colors: tuple[str, ...]
    shape: str | None
    size: str | None

    @staticmethod
    def from_prompt(prompt: str) -> ColorQuery:
        phrase = object_phrase(prompt)
        words = re.findall(r"[a-z]+", phrase.lower())
        colors = tuple(dict.fromkeys(COLOR_ALIASES.get(w, w) for w in words if COLOR_ALIASES.get(w, w) in COLORS))
        shape = "cube" if CUBE_WORDS & set(words) else "cylinder" if CYLINDER_WORDS & set(words) else None
        size = "small" if SMALL_WORDS & set(words) else "large" if LARGE_WORDS & set(words) else None
        return ColorQuery(phrase, colors, shape, size)

    def mask(self, rgb: NDArray[np.uint8]) -> NDArray[np.bool_]:
        return color_mask(rgb, [COLORS[color] for color in self.colors])


@dataclass(frozen=True)
class Blob:
    """A connected region of the colour mask and its chosen pixel."""

    pixels: int
    u: float
    v: float
    aspect: float  # height / width (3D when depth was available, else the image bounding box)
    width: float  # metres across when depth was available, else pixels (sqrt of area)


def find_blobs(mask: NDArray[np.bool_], frame: Frame, max_depth_m: float) -> list[Blob]:
    """Connected components of ``mask`` (after a 3x3 closing) big enough not to be noise, in label
    (raster) order; each measured on its true colour pixels, all in one pass (``regions``).

    The closing bridges highlight and JPEG speckle gaps; components are 8-connected, and under
    ``MIN_BLOB_PIXELS`` (and ``MIN_BLOB_FRACTION`` of the image) noise. The cost is linear in the
    pixel count whatever the image holds. A blob's pixel is its centroid, or the blob pixel nearest
    it when the centroid falls outside a non-convex blob.
    """
    if not mask.any():
        return []
    closed = close_3x3(mask) | mask
    min_pixels = max(MIN_BLOB_PIXELS, int(MIN_BLOB_FRACTION * mask.size))
    regions = measure_regions(closed, mask, min_pixels)
    if regions.count == 0:
        return []
    v, u = regions.centroids()
    nearest, squared = regions.nearest_to_centroid()
    outside = squared > 0.5  # the centroid falls outside a non-convex blob: take its nearest pixel
    u[outside], v[outside] = regions.columns[nearest[outside]], regions.rows[nearest[outside]]
    box_height, box_width = regions.box_sizes()
    aspect, width = box_height / box_width, np.sqrt(regions.sizes.astype(np.float64))
    if frame.has_3d:
        _extents_3d(regions, frame, max_depth_m, aspect, width)
    return [
        Blob(int(n), float(u_i), float(v_i), float(a), float(w))
        for n, u_i, v_i, a, w in zip(regions.sizes, u, v, aspect, width)
    ]


def _extents_3d(
    regions: Regions, frame: Frame, max_depth_m: float, aspect: NDArray[np.float64], width: NDArray[np.float64]
) -> None:
    """Overwrite ``aspect`` and ``width`` with 3D ones for blobs with ``MIN_BLOB_PIXELS`` valid depths:
    height = 5-95 % spread of world z, width = 5-95 % spread along the principal horizontal axis,
    over evenly spaced pixels of valid depth: all of a blob's up to ``MAX_EXTENT_POINTS``, fewer when
    the frame holds so many blobs that they would exceed ``EXTENT_POINTS_PER_FRAME`` together."""
    assert frame.depth_m is not None
    depth = frame.depth_m[regions.rows, regions.columns]
    valid = valid_depth_mask(depth, max_depth_m)
    group = regions.group[valid]
    use = np.bincount(group, minlength=regions.count) >= MIN_BLOB_PIXELS
    chosen = use[group]
    if not chosen.any():
        return
    per_blob = min(MAX_EXTENT_POINTS, max(MIN_EXTENT_POINTS, EXTENT_POINTS_PER_FRAME // int(use.sum())))
    chosen[chosen] = spaced_subset(group[chosen], regions.count, per_blob)
    group = group[chosen]
    points = pixels_to_world(
        regions.columns[valid][chosen],
        regions.rows[valid][chosen],
        depth[valid][chosen],
        frame.intrinsics,
        frame.world_from_camera,
    )
    z_low, z_high = group_percentiles(points[:, 2], group, regions.count, (5.0, 95.0))
    spread = np.maximum(principal_spread(points[:, :2], group, regions.count), 1e-4)
    aspect[use] = (z_high - z_low)[use] / spread[use]
    width[use] = spread[use]


def blob_score(blob: Blob, query: ColorQuery) -> float:
    """Higher is better: pixel area (or size rank), times a shape factor in [0.5, 1].

    Shape uses the blob's height over width (3D when the frame has depth, else the image bounding
    box): a cube is ~1, the project's cylinders are flat discs (0.5) or tall cans (> 1.5), so
    "cylinder" prefers a ratio away from 1. A tie-breaker among blobs of the colour, not a shape
    classifier: a cylinder as tall as it is wide reads as a cube, and occlusion changes the ratio.
    Size words ("small", "large") rank by width (metres with depth, else sqrt of pixel area).
    """
    if query.size == "small":
        score = 1.0 / blob.width
    elif query.size == "large":
        score = blob.width
    else:
        score = float(blob.pixels)
    if query.shape is not None:
        squareness = math.exp(-abs(math.log(max(blob.aspect, 1e-3))))  # 1 for aspect 1
        score *= 0.5 + 0.5 * (squareness if query.shape == "cube" else 1.0 - squareness)
    return score


class ColorBackend:
    """HSV colour segmentation, answering in MolMo's ``<point x=".." y="..">`` percent format."""

    name = "color"

    def __init__(self, max_depth_m: float) -> None:
        self.max_depth_m = max_depth_m

    def answer(self, prompt: str, frames: Sequence[Frame], segment_names: Mapping[int, str]) -> list[FrameAnswer]:
        query = ColorQuery.from_prompt(prompt)
        if not query.colors:
            known = ", ".join(sorted({*COLORS, *COLOR_ALIASES}))
            text = f"There are none. (color backend: {wire.preview(query.phrase, 200)} names no colour it knows; known: {known})"
            return [FrameAnswer(frame.name, text, 0.0) for frame in frames]
        answers = []
        for frame in frames:
            blobs = find_blobs(query.mask(frame.rgb), frame, self.max_depth_m)
            if not blobs:
                text = f"There are none. (color backend: no {'/'.join(query.colors)} region in this view)"
                answers.append(FrameAnswer(frame.name, text, 0.0))
                continue
            scored = max(blobs, key=lambda blob: blob_score(blob, query))
            text = format_point_answer(
                pixel_to_percent(scored.u, frame.width), pixel_to_percent(scored.v, frame.height), query.phrase
            )
            answers.append(FrameAnswer(frame.name, text, blob_score(scored, query)))
        return answers


def create(options: BackendOptions) -> ColorBackend:
    return ColorBackend(options.max_depth_m)
