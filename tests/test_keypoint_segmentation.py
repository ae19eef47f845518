"""The color backend's segmentation: one labelling per frame whatever the image holds, the same
blobs (pixels, centroid, extents) as a per-blob reference, the same mask as the float HSV
definition, and adversarial frames (thousands of dots) answered through a real server."""

from __future__ import annotations

import numpy as np
import pytest
from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import build_server
from homer_client.geometry import pose_to_matrix, quat_from_rotvec
from homer_client.keypoints import KeypointClient
from scipy import ndimage

from homer_keypoints.backends import BackendRegistry, Frame
from homer_keypoints.backends import regions as regions_module
from homer_keypoints.backends.color import COLORS, MIN_BLOB_PIXELS, find_blobs
from homer_keypoints.backends.colormask import color_mask, rgb_to_hsv
from homer_keypoints.backends.regions import close_3x3
from homer_keypoints.backproject import pixels_to_world, valid_depth_mask

RED = (220, 20, 20)
EIGHT = np.ones((3, 3), bool)


def _dots(height: int, width: int, spacing: int) -> np.ndarray:
    """Black with a 1-pixel red dot every ``spacing`` pixels: thousands of components, none a blob."""
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[::spacing, ::spacing] = RED
    return rgb


def _squares(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Thousands of 11x11 red squares 3 px apart (each big enough to count, too far apart for the
    closing to join) and, 4 px clear of them, one 40x40 square: the image and its mask."""
    rows, columns = np.mgrid[0:height, 0:width]
    big = (abs(rows - height // 2 + 0.5) < 20) & (abs(columns - width // 2 + 0.5) < 20)
    clear = (abs(rows - height // 2 + 0.5) < 24) & (abs(columns - width // 2 + 0.5) < 24)
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb[((rows % 14 < 11) & (columns % 14 < 11) & ~clear) | big] = RED
    return rgb, big


@pytest.fixture(scope="module")
def server():
    running = build_server(
        [add_to_server(KeypointServicer(BackendRegistry(["color"]), "color"))], [SERVICE_NAME], port=0
    )
    yield running
    running.stop(grace=None)


def test_a_frame_of_red_dots_is_segmented_in_one_pass(monkeypatch) -> None:
    calls = []
    real_label = ndimage.label

    def counting_label(*args, **kwargs):
        calls.append(1)
        return real_label(*args, **kwargs)

    monkeypatch.setattr(regions_module.ndimage, "label", counting_label)
    backend = BackendRegistry(["color"]).get("color")
    rgb, big = _squares(480, 640)
    components = real_label(color_mask(rgb, [COLORS["red"]]), structure=EIGHT)[1]
    assert components > 1000  # each of them once cost a scan of the whole image
    (answer,) = backend.answer("red cube", [Frame("base1", rgb)], {})
    assert len(calls) == 1
    (blob,) = [b for b in find_blobs(color_mask(rgb, [COLORS["red"]]), Frame("a", rgb), 10.0) if b.pixels == 1600]
    assert big[int(blob.v), int(blob.u)] and "<point" in answer.text


def test_thousands_of_dots_and_squares_are_answered_through_the_server(server) -> None:
    rgb, big = _squares(1024, 1024)
    K = np.array([[900.0, 0.0, 511.5], [0.0, 900.0, 511.5], [0.0, 0.0, 1.0]])
    calibrated = {"depth": np.full((1024, 1024), 1.5, np.float32), "intrinsics": K, "world_from_camera": np.eye(4)}
    with KeypointClient(server.address, timeout_s=60.0, retry_deadline_s=2.0) as client:
        for extra in ({}, calibrated):  # pixels only, and with every blob's 3D extent measured
            (point,) = client.locate("red cube", [{"name": "base1", "rgb": rgb, **extra}]).points
            assert big[int(round(point.v)), int(round(point.u))]
        dots = client.locate("red cube", [{"name": "base1", "rgb": _dots(1024, 1024, 4)}])
        assert dots.points == () and "no red region" in dots.raw_answer
        black = client.locate("red cube", [{"name": "base1", "rgb": np.zeros((1024, 1024, 3), np.uint8)}])
        assert black.points == ()


def _reference_blobs(mask: np.ndarray, frame: Frame, max_depth_m: float) -> list[tuple]:
    """Blob statistics computed one blob at a time, by definition (pixels, u, v, aspect, width)."""
    closed = ndimage.binary_closing(mask, structure=EIGHT) | mask
    labels, count = ndimage.label(closed, structure=EIGHT)
    min_pixels = max(MIN_BLOB_PIXELS, int(1e-4 * mask.size))
    blobs = []
    for index in range(1, count + 1):
        rows, columns = np.nonzero((labels == index) & mask)
        if rows.size < min_pixels:
            continue
        v, u = rows.mean(), columns.mean()
        nearest = int(np.argmin((rows - v) ** 2 + (columns - u) ** 2))
        if (rows[nearest] - v) ** 2 + (columns[nearest] - u) ** 2 > 0.5:
            u, v = columns[nearest], rows[nearest]
        aspect = (np.ptp(rows) + 1) / (np.ptp(columns) + 1)
        width = np.sqrt(rows.size)
        if frame.has_3d:
            depth = frame.depth_m[rows, columns]
            valid = valid_depth_mask(depth, max_depth_m)
            if valid.sum() >= MIN_BLOB_PIXELS:
                points = pixels_to_world(
                    columns[valid], rows[valid], depth[valid], frame.intrinsics, frame.world_from_camera
                )
                low, high = np.percentile(points[:, 2], [5, 95])
                xy = points[:, :2] - points[:, :2].mean(axis=0)
                along = xy @ np.linalg.svd(xy, full_matrices=False)[2][0]
                a_low, a_high = np.percentile(along, [5, 95])
                width = max(a_high - a_low, 1e-4)
                aspect = (high - low) / width
        blobs.append((rows.size, float(u), float(v), float(aspect), float(width)))
    return blobs


def test_blobs_are_those_a_per_blob_reference_measures() -> None:
    h, w = 120, 160
    rows, columns = np.mgrid[0:h, 0:w]
    mask = np.zeros((h, w), bool)
    mask[10:30, 10:40] = True  # a box
    mask[50:90, 20:60] = ((rows[50:90, 20:60] - 70) ** 2 + (columns[50:90, 20:60] - 40) ** 2) <= 400  # a disc
    mask[60:100, 100:150] = True
    mask[70:100, 110:150] = False  # an L: its centroid lies outside it
    mask[5, 150], mask[100, 5] = True, True  # noise dots
    depth = (1.0 + 0.002 * columns + 0.001 * rows).astype(np.float32)
    depth[15:18, 12:20] = np.nan  # holes inside the box
    K = np.array([[120.0, 0.0, 80.0], [0.0, 120.0, 60.0], [0.0, 0.0, 1.0]])
    T = pose_to_matrix([0.2, -0.1, 1.3], quat_from_rotvec([2.3, 0.2, -0.3]))
    for frame in (Frame("a", np.zeros((h, w, 3), np.uint8)), Frame("a", np.zeros((h, w, 3), np.uint8), depth, K, T)):
        got = [(b.pixels, b.u, b.v, b.aspect, b.width) for b in find_blobs(mask, frame, 10.0)]
        expected = _reference_blobs(mask, frame, 10.0)
        assert len(got) == 3 and [g[0] for g in got] == [e[0] for e in expected]
        np.testing.assert_allclose([g[1:] for g in got], [e[1:] for e in expected], rtol=1e-9, atol=1e-9)


def test_the_colour_mask_is_the_float_hsv_definition() -> None:
    rgb = np.random.default_rng(3).integers(0, 256, (200, 300, 3), dtype=np.uint8)
    hsv = rgb_to_hsv(rgb)
    for name, region in COLORS.items():
        fast, reference = color_mask(rgb, [region]), region.contains(hsv)
        differ = fast != reference
        # Only pixels whose exact hue is an interval's end (float64 rounding tips them) may differ.
        ends = np.array([end for interval in region.hue_deg for end in interval] or [np.inf])
        on_an_end = np.min(np.abs(hsv[..., 0][..., None] - ends), axis=-1) < 1e-9
        assert not np.any(differ & ~on_an_end), name
        assert fast[differ].all(), name  # exact arithmetic keeps the ends inside
    both = color_mask(rgb, [COLORS["red"], COLORS["white"]])
    np.testing.assert_array_equal(both, color_mask(rgb, [COLORS["red"]]) | color_mask(rgb, [COLORS["white"]]))


def test_the_shifted_closing_is_scipys_binary_closing() -> None:
    rng = np.random.default_rng(5)
    for shape, density in [
        ((1, 1), 1.0),
        ((1, 7), 0.6),
        ((2, 2), 1.0),
        ((3, 3), 0.9),
        ((61, 83), 0.5),
        ((90, 40), 0.15),
    ]:
        mask = rng.random(shape) < density
        np.testing.assert_array_equal(
            close_3x3(mask), ndimage.binary_closing(mask, structure=EIGHT), err_msg=str(shape)
        )
