"""The robot's cameras: recorded replay, the RTSP reader on a video file, RealSense's missing extra,
the fused point cloud in the arm-mount frame and stale frames."""

from __future__ import annotations

import importlib.util
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from homer_client.geometry import yaw_to_quat

from homer_policy.data.store import DatasetWriter
from homer_robot.cameras.base import Camera, CameraError, CameraFrame, load_base_from_camera, load_intrinsics
from homer_robot.cameras.pointcloud import HOMER_CROP_BOX, fuse_point_cloud
from homer_robot.cameras.realsense import RealSenseCamera
from homer_robot.cameras.recorded import RecordedCamera, RecordingEnded, write_frame_folder
from homer_robot.cameras.rtsp import RtspCamera, gstreamer_pipeline, kinova_color_url
from homer_robot.frames import planar_pose_to_matrix

CAMERAS = ("base1", "wrist")
H, W = 12, 16


def write_dataset(path: Path, steps: int = 5) -> list[dict]:
    """One episode of ``steps`` random frames; returns the observations written."""
    rng = np.random.default_rng(0)
    writer = DatasetWriter(path, cameras=CAMERAS, image_size=(H, W), control_hz=10.0, num_points=8)
    observations = []
    with writer.episode(task="cube", seed=0) as ep:
        for t in range(steps):
            base_pose = np.array([0.1 * t, -0.2, 0.3 * t])
            world_from_camera = planar_pose_to_matrix(base_pose) @ camera_pose(np.radians(30.0), 0.2 + 0.01 * t)
            obs = {
                "rgb": {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in CAMERAS},
                "depth": {c: rng.uniform(0.2, 2.0, (H, W)).astype(np.float32) for c in CAMERAS},
                "intrinsics": {c: np.array([[20.0 + t, 0, W / 2], [0, 20.0 + t, H / 2], [0, 0, 1]]) for c in CAMERAS},
                "world_from_camera": {c: world_from_camera for c in CAMERAS},
                "point_cloud": rng.random((8, 6), dtype=np.float32),
                "ee_pose_world": np.r_[0.5, 0, 0.5, yaw_to_quat(0.0)],
                "ee_pose_base": np.r_[0.5, 0, 0.5, yaw_to_quat(0.0)],
                "gripper_opening": 0.0,
                "base_pose": base_pose,
                "q": np.zeros(10),
            }
            ep.add_step(obs, {"ee_target_world": obs["ee_pose_world"], "gripper": 0.0, "mode": "dense", "segment": 0})
            observations.append(obs)
    return observations


def camera_pose(pitch_down_rad: float, x_m: float, y_m: float = 0.0, z_m: float = 1.0) -> np.ndarray:
    """base_from_camera of a camera at (x, y, z) looking forward (base +x), tilted down by ``pitch_down_rad``."""
    forward_down = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV axes in the base frame
    c, s = np.cos(pitch_down_rad), np.sin(pitch_down_rad)
    pitch = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about base y: +x tilts towards -z
    transform = np.eye(4)
    transform[:3, :3] = pitch @ forward_down
    transform[:3, 3] = x_m, y_m, z_m
    return transform


def test_recorded_camera_replays_the_stored_frames_with_their_calibration(tmp_path: Path) -> None:
    observations = write_dataset(tmp_path / "data")
    camera = RecordedCamera.from_dataset(tmp_path / "data", "base1", episode=0)
    assert isinstance(camera, Camera)
    stamps = []
    for t, obs in enumerate(observations):
        frame = camera.read()
        assert frame.frame_index == t
        np.testing.assert_array_equal(frame.rgb, obs["rgb"]["base1"])
        np.testing.assert_array_equal(frame.depth_m, obs["depth"]["base1"])
        np.testing.assert_allclose(frame.intrinsics, obs["intrinsics"]["base1"])
        np.testing.assert_allclose(frame.world_from_camera, obs["world_from_camera"]["base1"])
        np.testing.assert_allclose(frame.base_from_camera, camera_pose(np.radians(30.0), 0.2 + 0.01 * t), atol=1e-12)
        stamps.append(frame.timestamp_s)
    assert np.all(np.diff(stamps) > 0)
    with pytest.raises(RecordingEnded, match="all 5 frames"):
        camera.read()


def test_recorded_camera_in_realtime_keeps_the_recorded_spacing(tmp_path: Path) -> None:
    write_dataset(tmp_path / "data", steps=3)
    camera = RecordedCamera.from_dataset(tmp_path / "data", "wrist", realtime=True)
    first = camera.read()
    assert first.frame_index == 0
    time.sleep(0.25)  # 10 Hz: frame 2 is due at 0.2 s, frame 1 was skipped as a live camera would
    later = camera.read()
    assert later.frame_index == 2
    assert later.timestamp_s - first.timestamp_s == pytest.approx(0.2)
    time.sleep(0.15)
    with pytest.raises(RecordingEnded):
        camera.read()


def test_recorded_camera_replays_a_folder_of_png_and_npy(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    K = np.array([[30.0, 0, 8], [0, 30.0, 6], [0, 0, 1]])
    frames = [
        CameraFrame("base2", rng.integers(0, 256, (H, W, 3), dtype=np.uint8), rng.random((H, W), np.float32), K, t, t)
        for t in (0.0, 0.05, 0.12)
    ]
    camera = RecordedCamera.from_folder(write_frame_folder(tmp_path / "base2", frames))
    for frame in frames:
        read = camera.read()
        assert read.name == "base2"
        np.testing.assert_array_equal(read.rgb, frame.rgb)
        np.testing.assert_array_equal(read.depth_m, frame.depth_m)
        np.testing.assert_allclose(read.intrinsics, K)


def write_video(path: Path, colours_rgb: list[tuple[int, int, int]]) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (W * 4, H * 4))
    assert writer.isOpened()
    for colour in colours_rgb:
        writer.write(np.full((H * 4, W * 4, 3), colour[::-1], dtype=np.uint8))  # OpenCV writes BGR
    writer.release()
    return path


def test_rtsp_reader_gives_rgb_and_keeps_only_the_latest_frame(tmp_path: Path) -> None:
    colours = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (200, 30, 120)]
    video = write_video(tmp_path / "stream.avi", colours)
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    (tmp_path / "wrist.json").write_text(json.dumps({"intrinsics": K.tolist()}))
    with RtspCamera(video, intrinsics=tmp_path / "wrist.json", max_fps=None) as camera:
        assert camera.finished.wait(5.0)
        frame = camera.read()
        again = camera.read()
    assert camera.frames_decoded == len(colours)
    assert frame.frame_index == again.frame_index == len(colours) - 1  # the newest, never a queue of old ones
    assert frame.depth_m is None and frame.rgb.shape == (H * 4, W * 4, 3)
    np.testing.assert_allclose(frame.rgb.reshape(-1, 3).mean(axis=0), colours[-1], atol=8)
    np.testing.assert_allclose(frame.intrinsics, K)


def test_rtsp_reader_paces_reads_and_names_a_source_it_cannot_open(tmp_path: Path) -> None:
    video = write_video(tmp_path / "stream.avi", [(10, 20, 30)] * 6)
    start = time.monotonic()
    with RtspCamera(video, max_fps=20.0) as camera:
        assert camera.finished.wait(5.0)
    assert time.monotonic() - start >= 5 / 20.0
    with pytest.raises(CameraError, match="cannot open video source"):
        RtspCamera(tmp_path / "missing.avi")
    assert kinova_color_url("10.0.0.7") == "rtsp://10.0.0.7/color"
    assert "latency=0" in gstreamer_pipeline(kinova_color_url()) and "drop=true" in gstreamer_pipeline("x")


@pytest.mark.skipif(importlib.util.find_spec("pyrealsense2") is not None, reason="pyrealsense2 is installed")
def test_realsense_without_pyrealsense2_names_the_extra() -> None:
    with pytest.raises(CameraError, match=r"homer\[realsense\]"):
        RealSenseCamera("247122072471", "base1")


def plane_depth(K: np.ndarray, base_from_camera: np.ndarray, height_m: float) -> np.ndarray:
    """Depth (H, W) of the horizontal plane z = ``height_m`` (base frame) seen by a camera; 0 where missed."""
    rows, columns = np.mgrid[0:48, 0:64]
    rays = np.stack([(columns - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(rows.shape)], axis=-1)
    rays_z_base = rays @ base_from_camera[2, :3]
    with np.errstate(divide="ignore"):
        depth = (height_m - base_from_camera[2, 3]) / rays_z_base
    return np.where(depth > 0, depth, 0.0).astype(np.float32)


def test_fused_cloud_recovers_a_plane_in_the_arm_mount_frame_and_crops_to_the_box() -> None:
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    table_m = 0.1  # base frame: arm-mount z = 0.1 - 0.3948, inside the box
    poses = [camera_pose(np.radians(50.0), 0.1, y_m=0.15), camera_pose(np.radians(40.0), 0.0, y_m=-0.2, z_m=0.9)]
    frames = [
        CameraFrame(f"base{i}", np.full((48, 64, 3), 40 * i, np.uint8), plane_depth(K, pose, table_m), K, 0.0, 0, pose)
        for i, pose in enumerate(poses)
    ]
    points_base, colours = fuse_point_cloud(frames)
    arm_mount = points_base - [0.1199, 0.0, 0.3948]
    assert len(points_base) > 500
    np.testing.assert_allclose(arm_mount[:, 2], table_m - 0.3948, atol=1e-3)
    assert np.all(HOMER_CROP_BOX.mask(arm_mount))
    assert arm_mount[:, 0].min() >= 0.2 and arm_mount[:, 0].max() <= 1.0 and np.abs(arm_mount[:, 1]).max() <= 0.5
    assert len(points_base) < sum(int((f.depth_m > 0).sum()) for f in frames)  # some of the plane lies outside
    assert set(np.unique(colours[:, 0] * 255).round()) <= {0.0, 40.0}

    world_from_base = planar_pose_to_matrix(np.array([1.0, 2.0, np.pi / 2]))
    points_world, _ = fuse_point_cloud(frames, world_from_base=world_from_base)
    np.testing.assert_allclose(points_world, points_base @ world_from_base[:3, :3].T + world_from_base[:3, 3])
    with pytest.raises(CameraError, match="base_from_camera"):
        fuse_point_cloud([CameraFrame("wrist", frames[0].rgb, frames[0].depth_m, K, 0.0, 0)])


def test_a_stale_frame_is_reported_by_its_age() -> None:
    frame = CameraFrame("wrist", np.zeros((2, 2, 3), np.uint8), None, None, timestamp_s=100.0, frame_index=3)
    assert frame.age_s(now=100.25) == pytest.approx(0.25)
    assert frame.is_stale(0.2, now=100.25) and not frame.is_stale(0.3, now=100.25)
    fresh = CameraFrame("wrist", frame.rgb, None, None, timestamp_s=time.monotonic(), frame_index=4)
    assert not fresh.is_stale(1.0)


def test_calibration_and_intrinsics_files_are_read_defensively(tmp_path: Path) -> None:
    pose = camera_pose(0.3, 0.1)
    good = tmp_path / "base1.json"
    good.write_text(json.dumps({"camera": "base1", "base_from_camera": pose.tolist(), "rms_px": 0.4}))
    np.testing.assert_allclose(load_base_from_camera(good, "base1"), pose)
    with pytest.raises(CameraError, match="for camera 'base1', not 'base2'"):
        load_base_from_camera(good, "base2")
    with pytest.raises(CameraError, match="does not exist"):
        load_base_from_camera(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CameraError, match="not readable JSON"):
        load_base_from_camera(tmp_path / "bad.json")
    (tmp_path / "scaled.json").write_text(json.dumps({"base_from_camera": (2 * np.eye(4)).tolist()}))
    with pytest.raises(CameraError, match="bottom row|not a rotation"):
        load_base_from_camera(tmp_path / "scaled.json")
    with pytest.raises(CameraError, match="3x3"):
        load_intrinsics([[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(CameraError, match="rgb must be"):
        CameraFrame("x", np.zeros((2, 2), np.uint8), None, None, 0.0, 0)
