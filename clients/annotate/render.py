"""The images the tool shows: camera frames with the salient point marked, and the timeline bar.

Images are (H, W, 3) uint8. A camera frame is enlarged by a whole factor (nearest neighbour) to
about ``display_px`` on its long side, so that a 32 px frame stays readable in the browser.
"""

from __future__ import annotations

import numpy as np
from homer.clients.annotate.timeline import ARM, EpisodeLabels

from homer_policy.data.readers import DENSE, KEYPOSE

KEYPOSE_ARM_RGB = (66, 133, 244)  # blue
KEYPOSE_BASE_RGB = (156, 39, 176)  # purple
DENSE_RGB = (52, 168, 83)  # green
TERMINATE_RGB = (120, 120, 120)  # grey
NO_POINT_RGB = (234, 67, 53)  # red: a keypose without a salient point
MARKER_RGB = (255, 0, 255)


def enlarge(image: np.ndarray, display_px: int = 256) -> tuple[np.ndarray, int]:
    """``image`` repeated ``f = max(1, display_px // max(H, W))`` times along each axis, and ``f``."""
    factor = max(1, display_px // max(image.shape[:2]))
    return np.repeat(np.repeat(np.asarray(image, dtype=np.uint8), factor, axis=0), factor, axis=1), factor


def draw_marker(image: np.ndarray, uv: tuple[float, float], radius_px: int = 6) -> np.ndarray:
    """A copy of ``image`` with a ring of ``radius_px`` and a centre dot at pixel ``uv`` (u right, v down)."""
    out = np.array(image, dtype=np.uint8, copy=True)
    h, w = out.shape[:2]
    v, u = np.mgrid[0:h, 0:w]
    r = np.hypot(u - uv[0], v - uv[1])
    out[(np.abs(r - radius_px) < 1.0) | (r < 1.5)] = MARKER_RGB
    return out


def segment_colour(labels: EpisodeLabels, position: int) -> tuple[int, int, int]:
    segment = labels.segments[position]
    if segment.mode == KEYPOSE:
        return KEYPOSE_ARM_RGB if segment.kind == ARM else KEYPOSE_BASE_RGB
    return DENSE_RGB if segment.mode == DENSE else TERMINATE_RGB


def timeline_image(
    labels: EpisodeLabels, frame: int, selected: tuple[int, int] | None = None, width: int = 512, height: int = 40
) -> np.ndarray:
    """A bar of the episode's segments in their colours (keyposes without a point get a red top
    strip), black gaps between segments, the ``selected`` range ``[start, end)`` underlined in
    white and a white cursor at ``frame``."""
    bar = np.full((height, width, 3), 255, dtype=np.uint8)
    T = labels.num_steps

    def x(step: float) -> int:
        return int(round(step * width / T))

    body = slice(height // 4, height - height // 4)
    for i, segment in enumerate(labels.segments):
        a, b = x(segment.start), max(x(segment.end), x(segment.start) + 1)
        bar[body, a:b] = segment_colour(labels, i)
        if segment.mode == KEYPOSE and not segment.has_point:
            bar[body.start : body.start + max(2, height // 8), a:b] = NO_POINT_RGB
        bar[body, a : a + 1] = 0
    bar[: body.start] = 40
    bar[body.stop :] = 40
    if selected is not None:
        bar[body.stop + 2 : body.stop + 5, x(selected[0]) : max(x(selected[1]), x(selected[0]) + 1)] = 255
    cursor = min(x(frame + 0.5), width - 1)
    bar[:, max(0, cursor - 1) : cursor + 1] = 255
    return bar
