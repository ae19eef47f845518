"""Connected regions of a binary mask and per-region statistics, in time linear in the pixel count.

``measure_regions`` labels the components once (``scipy.ndimage.label``) and groups the measured
pixels by region (raster order inside a region, regions in label order); every statistic is then
one pass over the grouped pixels (``bincount`` / ``ufunc.reduceat``), never a scan of the image
per region, so thousands of regions cost what one does: O(N), O(M log M) for percentiles.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

EIGHT_CONNECTED: NDArray[np.bool_] = np.ones((3, 3), dtype=bool)


@dataclass(frozen=True)
class Regions:
    """The measured pixels of the kept regions, grouped: ``group[i]`` is pixel i's region (0-based,
    non-decreasing), ``sizes[g]`` region g's pixel count, ``starts[g]`` its first pixel's index."""

    rows: NDArray[np.intp]
    columns: NDArray[np.intp]
    group: NDArray[np.intp]
    sizes: NDArray[np.intp]
    starts: NDArray[np.intp]

    @property
    def count(self) -> int:
        return int(self.sizes.size)

    def centroids(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(mean row, mean column)`` per region."""
        return (
            np.add.reduceat(self.rows.astype(np.float64), self.starts) / self.sizes,
            np.add.reduceat(self.columns.astype(np.float64), self.starts) / self.sizes,
        )

    def nearest_to_centroid(self) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """Index (into ``rows``/``columns``) of each region's pixel nearest its centroid, and the
        squared distance; ties go to the first pixel in raster order."""
        v_mean, u_mean = self.centroids()
        squared = (self.rows - v_mean[self.group]) ** 2 + (self.columns - u_mean[self.group]) ** 2
        minima = np.minimum.reduceat(squared, self.starts)
        hits = np.flatnonzero(squared == minima[self.group])
        first = hits[np.searchsorted(self.group[hits], np.arange(self.count))]
        return first, minima

    def box_sizes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(height, width)`` in pixels of each region's bounding box."""
        height = np.maximum.reduceat(self.rows, self.starts) - np.minimum.reduceat(self.rows, self.starts) + 1
        width = np.maximum.reduceat(self.columns, self.starts) - np.minimum.reduceat(self.columns, self.starts) + 1
        return height.astype(np.float64), width.astype(np.float64)


def close_3x3(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``scipy.ndimage.binary_closing(mask, 3x3 square)`` (outside the image counts as 0), by
    separable shifts: dilation = OR of the 3x3 neighbourhood, then erosion = its AND."""
    dilated = _neighbourhood(mask, np.logical_or)
    eroded = _neighbourhood(dilated, np.logical_and)
    eroded[[0, -1], :] = False  # a border pixel has outside neighbours, which count as 0
    eroded[:, [0, -1]] = False
    return eroded


def _neighbourhood(mask: NDArray[np.bool_], combine: np.ufunc) -> NDArray[np.bool_]:
    rows = mask.copy()
    combine(rows[1:], mask[:-1], out=rows[1:])
    combine(rows[:-1], mask[1:], out=rows[:-1])
    both = rows.copy()
    combine(both[:, 1:], rows[:, :-1], out=both[:, 1:])
    combine(both[:, :-1], rows[:, 1:], out=both[:, :-1])
    return both


def measure_regions(connect: NDArray[np.bool_], measured: NDArray[np.bool_], min_pixels: int) -> Regions:
    """8-connected components of ``connect`` with at least ``min_pixels`` pixels of ``measured``
    (which must lie inside ``connect``), as grouped pixels of ``measured``."""
    labels, _ = ndimage.label(connect, structure=EIGHT_CONNECTED)
    flat = np.flatnonzero(measured)
    ids = labels.ravel()[flat]
    sizes = np.bincount(ids)
    keep = sizes >= min_pixels
    keep[0] = False  # background (never measured when measured lies inside connect)
    selected = keep[ids]
    flat = flat[selected]
    kept_sizes = sizes[keep].astype(np.intp)
    # regions in label order, raster order inside each (a stable sort; radix for < 65536 regions)
    group = (np.cumsum(keep) - 1)[ids[selected]].astype(np.uint16 if kept_sizes.size < 2**16 else np.intp)
    order = np.argsort(group, kind="stable")
    rows, columns = np.divmod(flat[order], measured.shape[1])
    starts = (np.cumsum(kept_sizes) - kept_sizes).astype(np.intp)
    return Regions(rows, columns, group[order].astype(np.intp), kept_sizes, starts)


def spaced_subset(group: NDArray[np.intp], count: int, max_per_group: int) -> NDArray[np.bool_]:
    """Every k-th element of each group (``k = ceil(n_g / max_per_group)``, from its first), so at
    most ``max_per_group`` of each and all of a group no larger; ``group`` must be non-decreasing.

    Bounds the cost of statistics that sort: a percentile of 4096 evenly spaced pixels of a blob is
    the blob's to within its pixel spacing.
    """
    sizes = np.bincount(group, minlength=count)
    if sizes.max(initial=0) <= max_per_group:
        return np.ones(group.size, dtype=bool)
    position = np.arange(group.size) - (np.cumsum(sizes) - sizes)[group]
    stride = np.maximum(-(-sizes // max_per_group), 1)
    return position % stride[group] == 0


def group_percentiles(
    values: NDArray[np.float64], group: NDArray[np.intp], count: int, percents: Sequence[float]
) -> NDArray[np.float64]:
    """``(len(percents), count)`` linear percentiles of ``values`` per region (NaN for an empty one).

    numpy's default: for ``n`` sorted values and ``p`` in [0, 100], ``h = p / 100 * (n - 1)`` and
    ``x_floor(h) + (x_ceil(h) - x_floor(h)) * (h - floor(h))``.
    """
    order = np.lexsort((values, group))
    ordered = values[order]
    sizes = np.bincount(group, minlength=count)
    starts = np.cumsum(sizes) - sizes
    present = np.flatnonzero(sizes > 0)
    n, first = sizes[present], starts[present]
    result = np.full((len(percents), count), np.nan)
    for row, percent in enumerate(percents):
        position = percent / 100.0 * (n - 1)
        below = np.floor(position).astype(np.intp)
        above = np.minimum(below + 1, n - 1)
        t = position - below
        low, high = ordered[first + below], ordered[first + above]
        step = high - low
        # numpy's own lerp: from the nearer end, so t = 1 gives exactly ``high``
        result[row, present] = np.where(t >= 0.5, high - step * (1.0 - t), low + step * t)
    return result


def principal_spread(
    xy: NDArray[np.float64], group: NDArray[np.intp], count: int, low: float = 5.0, high: float = 95.0
) -> NDArray[np.float64]:
    """Per region, the ``low``-``high`` percentile spread of its points along their principal axis.

    The axis has angle ``theta = atan2(2 S_xy, S_xx - S_yy) / 2`` for the centred second moments
    ``S`` (the eigenvector of the larger eigenvalue).
    """
    sizes = np.maximum(np.bincount(group, minlength=count), 1)
    centred = (
        xy - np.stack([np.bincount(group, weights=xy[:, k], minlength=count) / sizes for k in range(2)], axis=1)[group]
    )
    dx, dy = centred[:, 0], centred[:, 1]
    sxx = np.bincount(group, weights=dx * dx, minlength=count)
    syy = np.bincount(group, weights=dy * dy, minlength=count)
    sxy = np.bincount(group, weights=dx * dy, minlength=count)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    along = dx * np.cos(theta)[group] + dy * np.sin(theta)[group]
    spread = group_percentiles(along, group, count, (low, high))
    return spread[1] - spread[0]
