"""Cameras and point clouds against MuJoCo's geometry: depth semantics, back-projection, OpenCV
extrinsics, cropping, voxel pre-filter and farthest-point sampling."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
from homer.clients.sim.cameras import CameraRenderer, backproject_depth, intrinsics_from_fovy, project_points
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.sim.pointcloud import (
    WorkspaceCrop,
    farthest_point_indices,
    fuse_frames,
    sample_point_cloud,
    voxel_downsample_indices,
)
from homer_client.geometry import quat_to_matrix

from homer_wbc.robot_model import look_at_quat

CUBE_HALF_EXTENT_M = 0.02


def box_surface_distance(
    points: np.ndarray, centre: np.ndarray, rotation: np.ndarray, half_extents: np.ndarray
) -> np.ndarray:
    """|signed distance| of world points to the surface of a box (centre, world_from_box rotation, half-extents)."""
    local = (points - centre) @ rotation  # R^T (p - c), row-wise
    excess = np.abs(local) - half_extents
    outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
    inside = np.minimum(excess.max(axis=1), 0.0)
    return np.abs(outside + inside)


@pytest.fixture(scope="module")
def cube_observations() -> list[tuple[dict, dict]]:
    """(obs, object_poses) right after reset for three seeds of the ``cube`` task, with segmentation."""
    results = []
    env = HomerEnv("cube", EnvConfig(segmentation=True))
    for seed in (0, 1, 2):
        obs = env.reset(seed)
        results.append((obs, env.object_poses()))
    env.close()
    return results


def test_depth_is_distance_along_the_optical_axis() -> None:
    """A tilted camera over a floor plane: back-projected depth lands on z = 0 everywhere; the
    Euclidean range would not (it grows toward the image corners)."""
    spec = mujoco.MjSpec()
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05])
    spec.worldbody.add_light(pos=[0, 0, 3], dir=[0, 0, -1])
    position = np.array([0.2, -0.1, 1.2])
    spec.worldbody.add_camera(
        name="tilted", pos=position, quat=look_at_quat(position, np.array([1.0, 0.3, 0.0])), fovy=60
    )
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    renderer = CameraRenderer(model)
    try:
        frame = renderer.capture(data, "tilted", 60, 80)
    finally:
        renderer.close()
    assert frame.depth_m is not None and frame.depth_m.dtype == np.float32
    points = backproject_depth(frame.depth_m, frame.intrinsics, frame.world_from_camera)
    assert np.abs(points[..., 2]).max() < 1e-3
    # The camera centre's z axis (OpenCV forward) points at the look-at target.
    forward = frame.world_from_camera[:3, 2]
    expected = np.array([1.0, 0.3, 0.0]) - position
    assert np.allclose(forward, expected / np.linalg.norm(expected), atol=1e-6)
    # The image centre's ray hits the floor at the look-at point.
    centre = backproject_depth(frame.depth_m, frame.intrinsics, frame.world_from_camera)[29:31, 39:41].mean(axis=(0, 1))
    assert np.allclose(centre[:2], [1.0, 0.3], atol=0.02)


def test_intrinsics_from_fovy() -> None:
    K = intrinsics_from_fovy(90.0, 480, 640)
    assert K[0, 0] == pytest.approx(240.0) and K[1, 1] == pytest.approx(240.0)
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)
    with pytest.raises(ValueError):
        intrinsics_from_fovy(0.0, 10, 10)


def test_cube_pixels_backproject_onto_the_cube_faces(cube_observations: list[tuple[dict, dict]]) -> None:
    for obs, poses in cube_observations:
        cube_id = next(i for i, name in obs["segment_names"].items() if name == "green_cube")
        pose = poses["green_cube"]
        for cam in ("base1", "base2", "wrist"):
            mask = obs["segmentation"][cam] == cube_id
            assert mask.sum() >= 10, f"the cube should be visible in {cam}"
            points = backproject_depth(obs["depth"][cam], obs["intrinsics"][cam], obs["world_from_camera"][cam])[mask]
            distance = box_surface_distance(points, pose[:3], quat_to_matrix(pose[3:]), np.full(3, CUBE_HALF_EXTENT_M))
            assert distance.max() < 0.005, (cam, distance.max())


def test_projecting_the_cube_centre_lands_on_cube_pixels(cube_observations: list[tuple[dict, dict]]) -> None:
    """OpenCV extrinsics: K @ camera_from_world maps the cube centre into the cube's silhouette."""
    for obs, poses in cube_observations:
        cube_id = next(i for i, name in obs["segment_names"].items() if name == "green_cube")
        for cam in ("base1", "base2", "wrist"):
            camera_from_world = np.linalg.inv(obs["world_from_camera"][cam])
            homogeneous = obs["intrinsics"][cam] @ (camera_from_world @ np.append(poses["green_cube"][:3], 1.0))[:3]
            assert homogeneous[2] > 0, "the cube must be in front of the camera (OpenCV z forward)"
            u, v = np.rint(homogeneous[:2] / homogeneous[2]).astype(int)
            assert obs["segmentation"][cam][v, u] == cube_id, (cam, u, v)
            assert np.allclose(
                project_points(poses["green_cube"][:3], obs["intrinsics"][cam], obs["world_from_camera"][cam])[0, :2],
                homogeneous[:2] / homogeneous[2],
            )


def test_point_cloud_has_no_floor_and_lies_on_surfaces(cube_observations: list[tuple[dict, dict]]) -> None:
    for obs, poses in cube_observations:
        cloud = obs["point_cloud"]
        assert cloud.shape == (1024, 6) and cloud.dtype == np.float32
        assert cloud[:, 2].min() >= 0.02 - 1e-6
        assert 0.0 <= cloud[:, 3:].min() and cloud[:, 3:].max() <= 1.0
        pose = poses["green_cube"]
        near_cube = np.linalg.norm(cloud[:, :3] - pose[:3], axis=1) < 0.05
        assert near_cube.sum() >= 10
        distance = box_surface_distance(
            cloud[near_cube, :3].astype(np.float64), pose[:3], quat_to_matrix(pose[3:]), np.full(3, CUBE_HALF_EXTENT_M)
        )
        assert distance.max() < 0.005
        # Cube points are green.
        green = cloud[near_cube, 3:]
        assert np.all(green[:, 1] > green[:, 0]) and np.all(green[:, 1] > green[:, 2])


def test_fusion_keeps_both_cameras_and_crops_to_the_box(cube_observations: list[tuple[dict, dict]]) -> None:
    from homer.clients.sim.cameras import CameraFrame

    obs, _ = cube_observations[0]
    frames = [
        CameraFrame(obs["rgb"][cam], obs["depth"][cam], None, obs["intrinsics"][cam], obs["world_from_camera"][cam])
        for cam in ("base1", "base2")
    ]
    wide = WorkspaceCrop(min_height_m=-1.0)
    all_points, _ = fuse_frames(frames, wide, np.eye(4))
    single, _ = fuse_frames(frames[:1], wide, np.eye(4))
    assert 0 < len(single) < len(all_points)
    assert all_points[:, 2].min() < 0.001  # the floor is there without the height crop
    narrow = WorkspaceCrop(x_range_m=(0.0, 1.0), y_range_m=(-0.3, 0.3))
    base_moved = np.eye(4)
    base_moved[:3, :3] = quat_to_matrix([np.cos(0.25), 0.0, 0.0, np.sin(0.25)])  # 0.5 rad yaw
    base_moved[:2, 3] = [0.2, 0.1]
    points, colours = fuse_frames(frames, narrow, base_moved)
    assert len(points) == len(colours) > 0
    in_base = (points[:, :2] - base_moved[:2, 3]) @ base_moved[:2, :2]
    assert in_base[:, 0].min() >= 0.0 and in_base[:, 0].max() <= 1.0 and np.abs(in_base[:, 1]).max() <= 0.3
    assert points[:, 2].min() >= 0.02


def _naive_fps(points: np.ndarray, count: int) -> np.ndarray:
    chosen = [int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))]
    distance = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(count - 1):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return np.array(chosen)


def test_farthest_point_indices_match_the_textbook_algorithm() -> None:
    points = np.random.default_rng(3).normal(size=(400, 3))
    assert np.array_equal(farthest_point_indices(points, 60), _naive_fps(points, 60))


def _surface_cloud(count: int, rng: np.random.Generator) -> np.ndarray:
    """Points on a 1 m x 0.8 m table top plus a 0.3 m box's top, as a camera would see surfaces."""
    table = np.column_stack([rng.uniform(0, 1.0, count), rng.uniform(0, 0.8, count), np.full(count, 0.5)])
    box_count = count // 5
    box = np.column_stack([rng.uniform(0.3, 0.6, box_count), rng.uniform(0.2, 0.5, box_count), np.full(box_count, 0.8)])
    return np.concatenate([table, box])


def _covering_radius(cloud: np.ndarray, sample: np.ndarray) -> float:
    """max over the cloud of the distance to the nearest sample point."""
    worst = 0.0
    for chunk in np.array_split(cloud, 20):
        d2 = ((chunk[:, None, :] - sample[None, :, :]) ** 2).sum(axis=2)
        worst = max(worst, float(np.sqrt(d2.min(axis=1).max())))
    return worst


def test_sampling_gives_distinct_points_that_cover_the_cloud() -> None:
    rng = np.random.default_rng(0)
    cloud = _surface_cloud(10_000, rng)
    colours = rng.uniform(0, 1, (len(cloud), 3)).astype(np.float32)
    sampled = sample_point_cloud(cloud, colours, 1024, max_candidates=4096)
    assert sampled.shape == (1024, 6) and sampled.dtype == np.float32
    assert len(np.unique(sampled[:, :3], axis=0)) == 1024
    # Every sampled point is a cloud point with its own colour.
    lookup = {tuple(p): c for p, c in zip(cloud.astype(np.float32), colours)}
    assert all(np.array_equal(lookup[tuple(p)], c) for p, c in zip(sampled[:, :3], sampled[:, 3:]))
    fps_radius = _covering_radius(cloud, sampled[:, :3].astype(np.float64))
    random_radius = _covering_radius(cloud, cloud[rng.choice(len(cloud), 1024, replace=False)])
    # 1024 points on ~0.9 m^2 of surface: a perfect hexagonal cover has a radius of ~1.8 cm;
    # exact FPS (a 2-approximation) reaches ~2.3 cm here, the voxel pre-filter ~2.9 cm.
    assert fps_radius < 0.032, fps_radius
    assert fps_radius < 0.7 * random_radius, (fps_radius, random_radius)
    exact = sample_point_cloud(cloud, colours, 1024, max_candidates=len(cloud))
    assert _covering_radius(cloud, exact[:, :3].astype(np.float64)) < 0.025


def test_small_clouds_are_kept_whole_and_repeated() -> None:
    points = np.random.default_rng(1).uniform(size=(100, 3))
    colours = np.zeros((100, 3), dtype=np.float32)
    sampled = sample_point_cloud(points, colours, 256)
    assert sampled.shape == (256, 6)
    assert len(np.unique(sampled[:, :3], axis=0)) == 100
    with pytest.raises(ValueError, match="empty"):
        sample_point_cloud(np.zeros((0, 3)), np.zeros((0, 3), np.float32), 16)


def test_voxel_downsample_keeps_one_point_per_voxel() -> None:
    points = np.random.default_rng(2).uniform(0, 0.1, size=(5000, 3))
    kept = voxel_downsample_indices(points, 0.02)
    cells = np.floor((points - points.min(axis=0)) / 0.02).astype(int)
    assert len(kept) == len(np.unique(cells, axis=0))  # one per occupied voxel
    assert len(np.unique(cells[kept], axis=0)) == len(kept)
    assert np.all(np.diff(kept) > 0)
    # The lowest index of each voxel.
    first = {}
    for index, cell in enumerate(map(tuple, cells)):
        first.setdefault(cell, index)
    assert sorted(first.values()) == kept.tolist()
