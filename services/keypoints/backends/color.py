"""The ``color`` backend: point at the best blob of the colour a prompt names (no weights).

Per frame:

1. **Colour words** in the prompt pick an HSV region (hue in degrees, saturation and value in
   [0, 1]): chromatic colours by hue with a minimum saturation and value, so that shading
   (which scales value) and mild highlights keep an object's pixels; white / grey / black by
   saturation and value alone. Several colour words ("red or orange") take the union.
2. **Mask clean-up**: a 3x3 binary closing bridges highlight and JPEG speckle gaps, then
   8-connected components; blobs under ``MIN_BLOB_PIXELS`` (and 0.01 % of the image) are noise.
   The components are labelled once and measured in one pass (``regions``), so the cost is
   linear in the pixel count whatever the image holds (a frame of thousands of dots included).
3. **Blob choice**: the largest blob, weighted by the shape and size words when present:
   - shape ("cube/box/block" vs "cylinder/can/disc") from the blob's 3D extent when the frame
     has depth: height (z range) over horizontal width (robust 5-95 % spread along the principal
     axis of its x-y points). A cube is ~1; the project's cylinders are flat discs (0.5) and
     cans are tall (> 1.5), so "cylinder" prefers a ratio away from 1. Without depth the image
     bounding box's aspect stands in. **Limits:** this is a tie-breaker among blobs of the
     requested colour, not a shape classifier -- a cylinder as tall as it is wide reads as a
     cube, and partial occlusion changes the ratio.
   - size ("small/little/tiny" vs "big/large") ranks by 3D width (else pixel area) instead.
4. **Pixel**: the blob's centroid, or the blob pixel nearest it when the centroid falls
   outside a non-convex blob.

**Colour test without a float image.** Saturation and value depend only on a pixel's largest
and smallest channel ``(M, m)``, so each region's bounds are a 256 x 256 table built once with
``rgb_to_hsv``'s float64 formula (``S = (M/255 - m/255) / (M/255)``, ``V = M/255``). Hue is the
ratio of two integers, ``hue = 60 (k C + d) / C`` with ``C = M - m`` and ``(k, d)`` = ``(0, G - B)``
(``(6, G - B)`` when G < B), ``(2, B - R)`` or ``(4, R - G)`` for a red, green or blue maximum, so
``low <= hue <= high`` is tested as ``low C <= 60 (k C + d) <= high C`` in integers. The mask is
the one ``ColorRegion.contains(rgb_to_hsv(rgb))`` gives, except where float64 rounding of a hue
lying exactly on an interval's end tips it across (exact arithmetic keeps both ends inclusive).

The answer is written as MolMo would (``<point x=".." y=".." alt="..">..</point>``, percent
of the image size) so the rest of the pipeline is the same for every backend; frames rank by
blob score. A prompt with no known colour word, or a colour found nowhere, answers with no
point and says why.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from services.keypoints.backends import BackendOptions, Frame, FrameAnswer
from services.keypoints.backends.regions import (
    Regions,
    close_3x3,
    group_percentiles,
    measure_regions,
    principal_spread,
    spaced_subset,
)
from services.keypoints.backproject import pixels_to_world, valid_depth_mask
from services.keypoints.parsing import format_point_answer, object_phrase, pixel_to_percent

MIN_BLOB_PIXELS = 4
MIN_BLOB_FRACTION = 1e-4
MIN_CHROMA_SATURATION = 0.35
MIN_CHROMA_VALUE = 0.12
# A blob's 3D extent is measured on at most MAX_EXTENT_POINTS evenly spaced pixels, and a frame's
# blobs on about EXTENT_POINTS_PER_FRAME together (but never fewer than MIN_EXTENT_POINTS a blob).
MAX_EXTENT_POINTS = 4096
EXTENT_POINTS_PER_FRAME = 1 << 15
MIN_EXTENT_POINTS = 16
CHUNK_PIXELS = 1 << 18  # the colour mask is computed in row blocks of about this many pixels


@dataclass(frozen=True)
class ColorRegion:
    """An HSV region: hue intervals in degrees (empty = any hue), saturation and value bounds."""

    hue_deg: tuple[tuple[float, float], ...]
    saturation: tuple[float, float] = (MIN_CHROMA_SATURATION, 1.0)
    value: tuple[float, float] = (MIN_CHROMA_VALUE, 1.0)

    def contains(self, hsv: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether each HSV pixel lies in the region (the definition ``mask`` computes faster)."""
        hue, saturation, value = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        inside = (saturation >= self.saturation[0]) & (saturation <= self.saturation[1])
        inside &= (value >= self.value[0]) & (value <= self.value[1])
        return inside & self.hue_contains(hue) if self.hue_deg else inside

    def hue_contains(self, hue: NDArray[np.float64]) -> NDArray[np.bool_]:
        in_hue = np.zeros(hue.shape, dtype=bool)
        for low, high in self.hue_deg:
            in_hue |= (hue >= low) & (hue <= high)
        return in_hue

    def hue_contains_scaled(self, sixty_c: NDArray[np.int32], chroma: NDArray[np.int32]) -> NDArray[np.bool_]:
        """``hue_contains`` of ``hue = sixty_c / chroma`` (0 where chroma is 0), without dividing:
        ``low <= hue <= high`` is ``low * C <= sixty_c <= high * C`` for C > 0."""
        in_hue = np.zeros(sixty_c.shape, dtype=bool)
        for low, high in self.hue_deg:
            in_hue |= (sixty_c >= low * chroma) & (sixty_c <= high * chroma)
        grey_inside = any(low <= 0.0 <= high for low, high in self.hue_deg)
        return in_hue if grey_inside else in_hue & (chroma > 0)

    def saturation_value_table(self) -> NDArray[np.bool_]:
        """``table[M * 256 + m]``: the saturation and value bounds for channel max M and min m."""
        return _saturation_value_table(self.saturation, self.value)


@functools.lru_cache(maxsize=64)
def _saturation_value_table(saturation: tuple[float, float], value: tuple[float, float]) -> NDArray[np.bool_]:
    largest, smallest = np.divmod(np.arange(256 * 256), 256)
    v = largest / 255.0
    chroma = v - smallest / 255.0
    s = np.divide(chroma, v, out=np.zeros_like(v), where=v > 0)
    table = (smallest <= largest) & (s >= saturation[0]) & (s <= saturation[1]) & (v >= value[0]) & (v <= value[1])
    table.flags.writeable = False
    return table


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


def rgb_to_hsv(rgb: NDArray[np.uint8]) -> NDArray[np.float64]:
    """HSV of a uint8 RGB image: hue in degrees [0, 360), saturation and value in [0, 1]."""
    x = rgb.astype(np.float64) / 255.0
    value = x.max(axis=-1)
    chroma = value - x.min(axis=-1)
    saturation = np.divide(chroma, value, out=np.zeros_like(value), where=value > 0)
    return np.stack([_hue_degrees(x, value, chroma), saturation, value], axis=-1)


def _hue_degrees(x: NDArray[np.float64], value: NDArray[np.float64], chroma: NDArray[np.float64]) -> NDArray[np.float64]:
    """Hue of float RGB in [0, 1]: 60 deg x ((G-B)/C mod 6 | (B-R)/C + 2 | (R-G)/C + 4) by max channel."""
    red, green, blue = x[..., 0], x[..., 1], x[..., 2]
    safe = np.where(chroma > 0, chroma, 1.0)
    hue = np.where(
        value == red,
        ((green - blue) / safe) % 6.0,
        np.where(value == green, (blue - red) / safe + 2.0, (red - green) / safe + 4.0),
    )
    return np.where(chroma > 0, hue * 60.0, 0.0)


def color_mask(rgb: NDArray[np.uint8], color_regions: Sequence[ColorRegion]) -> NDArray[np.bool_]:
    """Pixels of ``rgb`` inside any of ``color_regions``, as ``ColorRegion.contains(rgb_to_hsv(rgb))``
    defines them, without a float image (see the module docstring); row blocks of at most
    ``CHUNK_PIXELS`` bound the temporaries."""
    height, width = rgb.shape[:2]
    mask = np.zeros((height, width), dtype=bool)
    rows_per_chunk = max(1, CHUNK_PIXELS // max(width, 1))
    for top in range(0, height, rows_per_chunk):
        block = rgb[top : top + rows_per_chunk]
        largest = np.maximum(np.maximum(block[..., 0], block[..., 1]), block[..., 2])
        smallest = np.minimum(np.minimum(block[..., 0], block[..., 1]), block[..., 2])
        index = (largest.astype(np.intp) << 8) | smallest
        out = mask[top : top + rows_per_chunk]
        sixty_c, chroma = None, None
        for region in color_regions:
            passes = region.saturation_value_table()[index]
            if region.hue_deg and passes.any():
                if sixty_c is None:
                    sixty_c, chroma = _sixty_hue_chroma(block, largest, smallest)
                passes &= region.hue_contains_scaled(sixty_c, chroma)
            out |= passes
    return mask


def _sixty_hue_chroma(
    rgb: NDArray[np.uint8], largest: NDArray[np.uint8], smallest: NDArray[np.uint8]
) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """``(hue_deg x C, C)`` as exact integers, C = max - min channel (hue = their ratio; 0 when C = 0)."""
    red, green, blue = (rgb[..., k].astype(np.int16) for k in range(3))
    chroma = largest.astype(np.int16) - smallest
    sector = np.where(  # k C + d, at most 6 x 255 + 255: int16 is enough
        largest == rgb[..., 0],
        np.where(green >= blue, green - blue, 6 * chroma + green - blue),
        np.where(largest == rgb[..., 1], 2 * chroma + blue - red, 4 * chroma + red - green),
    )
    return 60 * sector.astype(np.int32), chroma.astype(np.int32)


@dataclass(frozen=True)
class ColorQuery:
    """What a prompt asks for: colours, and optional shape ("cube"/"cylinder") and size words."""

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
    (raster) order; each measured on its true colour pixels, all in one pass (``regions``)."""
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
        regions.columns[valid][chosen], regions.rows[valid][chosen], depth[valid][chosen],
        frame.intrinsics, frame.world_from_camera,
    )
    z_low, z_high = group_percentiles(points[:, 2], group, regions.count, (5.0, 95.0))
    spread = np.maximum(principal_spread(points[:, :2], group, regions.count), 1e-4)
    aspect[use] = (z_high - z_low)[use] / spread[use]
    width[use] = spread[use]


def blob_score(blob: Blob, query: ColorQuery) -> float:
    """Higher is better: pixel area (or size rank), times a shape factor in [0.5, 1]."""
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
    """HSV colour segmentation; see the module docstring."""

    name = "color"

    def __init__(self, max_depth_m: float) -> None:
        self.max_depth_m = max_depth_m

    def answer(self, prompt: str, frames: Sequence[Frame], segment_names: Mapping[int, str]) -> list[FrameAnswer]:
        query = ColorQuery.from_prompt(prompt)
        if not query.colors:
            known = ", ".join(sorted({*COLORS, *COLOR_ALIASES}))
            text = f"There are none. (color backend: {query.phrase!r} names no colour it knows; known: {known})"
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
