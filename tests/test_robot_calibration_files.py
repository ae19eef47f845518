"""What `homer calibrate` writes is what `homer run --calibration` reads."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from homer.clients.robot.camera_specs import CameraSpec, open_camera

from homer_robot.calibration import EyeToHandSolution, save_extrinsics


def test_a_camera_opened_with_the_calibration_folder_gets_the_extrinsics_calibrate_saved(tmp_path: Path) -> None:
    video = tmp_path / "wrist.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for _ in range(3):
        writer.write(np.full((48, 64, 3), 128, dtype=np.uint8))
    writer.release()
    base_from_camera = np.eye(4)
    base_from_camera[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    base_from_camera[:3, 3] = [0.4, -0.1, 0.9]
    solution = EyeToHandSolution(
        base_from_camera=base_from_camera,
        gripper_from_marker=np.eye(4),
        reprojection_rms_px=0.3,
        translation_residuals_m=np.zeros(3),
        rotation_residuals_deg=np.zeros(3),
    )
    save_extrinsics(tmp_path / "calib" / "wrist_extrinsics.json", "wrist", solution)

    camera = open_camera(CameraSpec("wrist", "rtsp", f"file://{video}"), tmp_path / "calib")
    try:
        frame = camera.read(timeout_s=5.0)
    finally:
        camera.close()
    np.testing.assert_allclose(frame.base_from_camera, base_from_camera, atol=1e-12)

    uncalibrated = open_camera(CameraSpec("wrist", "rtsp", f"file://{video}"), tmp_path / "elsewhere")
    try:
        assert uncalibrated.read(timeout_s=5.0).base_from_camera is None
    finally:
        uncalibrated.close()
