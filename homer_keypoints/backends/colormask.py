"""A pixel's colour test against an HSV region, without a float image.

A region is hue intervals in degrees (empty = any hue) and saturation and value bounds in [0, 1],
as ``rgb_to_hsv`` defines them (``V = M/255``, ``S = (M - m) / M`` for channel max M and min m).
``ColorRegion.contains(rgb_to_hsv(rgb))`` is the definition; ``color_mask`` computes the same mask
in integers, linear in the pixel count.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

MIN_CHROMA_SATURATION = 0.35
MIN_CHROMA_VALUE = 0.12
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


def rgb_to_hsv(rgb: NDArray[np.uint8]) -> NDArray[np.float64]:
    """HSV of a uint8 RGB image: hue in degrees [0, 360), saturation and value in [0, 1]."""
    x = rgb.astype(np.float64) / 255.0
    value = x.max(axis=-1)
    chroma = value - x.min(axis=-1)
    saturation = np.divide(chroma, value, out=np.zeros_like(value), where=value > 0)
    return np.stack([_hue_degrees(x, value, chroma), saturation, value], axis=-1)


def _hue_degrees(
    x: NDArray[np.float64], value: NDArray[np.float64], chroma: NDArray[np.float64]
) -> NDArray[np.float64]:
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
    defines them, without a float image; row blocks of at most ``CHUNK_PIXELS`` bound the temporaries.

    Saturation and value depend only on ``(M, m)``: each region's bounds are a 256 x 256 table built
    once with the float64 formula. Hue is ``60 (k C + d) / C`` with ``C = M - m`` and ``(k, d)`` =
    ``(0, G - B)`` (``(6, G - B)`` when G < B), ``(2, B - R)`` or ``(4, R - G)`` for a red, green or
    blue maximum, so ``low <= hue <= high`` is tested as ``low C <= 60 (k C + d) <= high C`` exactly.
    The mask differs from the definition only where float64 rounding tips a hue lying exactly on an
    interval's end across it (exact arithmetic keeps both ends inclusive).
    """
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
