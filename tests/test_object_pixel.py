"""Where the object a dense sample is about appears in each camera (the zoom augmentation's
centre): the projection maths on a hand-made camera, the hand-over to the gripper on a
hand-built episode, and the pixel on the cube in real collected demonstrations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from homer.cli import main
from homer.geometry import pose_to_matrix
from homer_policy.data.readers import DenseSamples, _EpisodeArrays, object_point_world, project_to_image
from homer_policy.data.store import open_dataset
from tests.test_dataset import measured_pose, write_hand_built


def test_projection_to_normalised_pixels_and_what_is_not_in_view() -> None:
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])  # 64 x 48, principal point at the centre
    world_from_camera = np.tile(np.eye(4), (5, 1, 1))
    world_from_camera[4, :3, 3] = [0.0, 0.0, 2.0]  # this camera sits past the point: it is behind it
    points = np.array([[0.0, 0.0, 1.0], [0.32, -0.24, 1.0], [2.0, 0.0, 1.0], [np.nan] * 3, [0.0, 0.0, 1.0]])
    pixels = project_to_image(points, world_from_camera, K, (48, 64))
    np.testing.assert_allclose(pixels[0], [0.0, 0.0], atol=1e-12)
    # u = 50 * 0.32 + 31.5 = 47.5 -> (47.5 + 0.5) / 64 * 2 - 1 = 0.5; v = -12 + 23.5 -> -0.5
    np.testing.assert_allclose(pixels[1], [0.5, -0.5], atol=1e-12)
    assert np.isnan(pixels[2:]).all()  # outside the image, unknown, behind the camera


def test_the_object_is_the_salient_point_until_the_gripper_closes_then_moves_with_the_hand(tmp_path: Path) -> None:
    write_hand_built(tmp_path / "hand")  # gripper command 0.05 t: closed from step 10, keyposes from 0 and 10
    arrays = _EpisodeArrays.load(open_dataset(tmp_path / "hand").episode(0))
    points = object_point_world(arrays)
    np.testing.assert_allclose(points[:10], np.tile([0.3, 0.2, 0.0], (10, 1)))
    np.testing.assert_allclose(points[10], [0.0, 0.1, 0.0], atol=1e-12)  # the closing step: the new segment's point
    ee_10, ee_11 = (pose_to_matrix(measured_pose(t)[:3], measured_pose(t)[3:]) for t in (10, 11))
    carried = ee_11 @ np.linalg.inv(ee_10) @ np.r_[0.0, 0.1, 0.0, 1.0]
    np.testing.assert_allclose(points[11], carried[:3], atol=1e-12)


@pytest.mark.slow
def test_the_object_pixel_lands_on_the_cube_in_the_wrist_camera(tmp_path: Path) -> None:
    data = tmp_path / "cube"
    assert main(["collect", "--task", "cube", "--episodes", "2", "--out", str(data), "--image-size", "64"]) == 0
    samples = DenseSamples(data, cameras=("base1", "wrist"), all_steps=True)
    on_cube = seen = 0
    for i in range(len(samples)):
        sample = samples[i]
        assert sample["object_pixel"].shape == (2, 2) and sample["object_pixel"].dtype == np.float32
        x, y = sample["object_pixel"][1]
        if not np.isfinite(x):
            continue
        seen += 1
        u, v = int((x + 1) / 2 * 64), int((y + 1) / 2 * 64)
        patch = sample["images"][1][max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].astype(int)
        green = (patch[..., 1] > patch[..., 0] + 40) & (patch[..., 1] > patch[..., 2] + 40)
        on_cube += bool(green.any())
    assert seen >= 0.5 * len(samples)  # the wrist camera sees the cube for most of a demonstration
    assert on_cube >= 0.95 * seen, f"the object pixel is on the green cube in {on_cube} of {seen} wrist images"
