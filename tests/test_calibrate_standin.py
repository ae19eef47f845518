"""``homer calibrate`` end to end on the stand-in robot: its arm server moves the MuJoCo TidyBot++ holding
the ArUco marker (``--marker``), its camera server renders base1 and base2 at 480 x 640, and the
extrinsics written match the model's camera poses."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
from homer.clients.robot.standin import StandinConfig, StandinServers
from homer.clients.robot.standin_cameras import StandinCameraServer
from homer.clients.robot.standin_sim import add_marker_plate
from homer.clients.sim.cameras import MUJOCO_FROM_OPENCV
from scipy.spatial.transform import Rotation

from homer.cli import main
from homer_robot import frames, tidybot
from homer_wbc.robot_model import ARM_RETRACT_Q, TIDYBOT_ARM_MOUNT, build_robot_spec

AUTHKEY = "calibrate stand-in key"
BASE_CAMERAS = ("base1", "base2")


class Standin:
    """The stand-in's arm and camera servers in this process (the base server too, unused)."""

    def __init__(self, marker: bool) -> None:
        self.servers = StandinServers(StandinConfig(base_port=0, arm_port=0, marker=marker), AUTHKEY.encode())
        self.cameras = StandinCameraServer(
            self.servers.robot, 0, AUTHKEY.encode(), cameras=BASE_CAMERAS, image_hw=(720, 960), fps=5.0
        )

    def arguments(self, out: Path) -> list[str]:
        arm_host, arm_port = self.servers.addresses[1]
        cameras = ",".join(f"{name}=standin:{self.cameras.address[1]}" for name in BASE_CAMERAS)
        return ["calibrate", "--arm-server", f"{arm_host}:{arm_port}", "--cameras", cameras, "--out", str(out)]

    def base_from_camera(self, name: str) -> np.ndarray:
        """(4, 4) pose of camera ``name`` in ``base_link``, OpenCV axes, from the stand-in's model."""
        robot = self.servers.robot
        with robot.lock:
            base, camera = robot.data.body("base_link"), robot.data.cam(name)
            world_from_base, world_from_camera = np.eye(4), np.eye(4)
            world_from_base[:3, :3], world_from_base[:3, 3] = base.xmat.reshape(3, 3), base.xpos
            world_from_camera[:3, :3] = camera.xmat.reshape(3, 3) @ MUJOCO_FROM_OPENCV
            world_from_camera[:3, 3] = camera.xpos
        return np.linalg.inv(world_from_base) @ world_from_camera

    def arm_q(self) -> np.ndarray:
        return frames.wrap_to_pi(self.servers.robot.arm_q())

    def close(self) -> None:
        self.cameras.close()
        self.servers.close()


@pytest.fixture
def standin_with_marker() -> Iterator[Standin]:
    standin = Standin(marker=True)
    yield standin
    standin.close()


@pytest.fixture(autouse=True)
def authkey(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, AUTHKEY)


def test_the_marker_plate_rides_the_gripper_without_collision_or_mass_worth_mentioning() -> None:
    plain = build_robot_spec(floor=False, keyframes=False, arm_mount=TIDYBOT_ARM_MOUNT).compile()
    spec = build_robot_spec(floor=False, keyframes=False, arm_mount=TIDYBOT_ARM_MOUNT)
    add_marker_plate(spec)
    model = spec.compile()
    geom = model.geom("calibration_marker")
    assert geom.contype[0] == 0 and geom.conaffinity[0] == 0 and model.body(geom.bodyid[0]).name == "tool"
    assert 0.0 < mujoco.mj_getTotalmass(model) - mujoco.mj_getTotalmass(plain) < 0.002  # kg


def test_homer_calibrate_on_the_standin_finds_both_base_cameras_within_5_mm_and_1_degree(
    standin_with_marker: Standin, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The marker's solve alone: on the rendered scene (a bare floor, the arm and a cube) ICP slides base2's
    # cloud along the floor (fitness about 0.67, some 4 cm and 6 degrees), a correction calibrate refuses
    # as more than a refinement (tests/test_calibration.py checks that guard).
    code = main(standin_with_marker.arguments(tmp_path) + ["--no-icp"])  # the default --settle-s
    captured = capsys.readouterr()
    assert code == 0, captured.err
    for name in ("base1_extrinsics.json", "base2_extrinsics.json", "fused_cloud_top.png"):
        assert (tmp_path / name).is_file() and str(tmp_path / name) in captured.out
    for name in BASE_CAMERAS:
        record = json.loads((tmp_path / f"{name}_extrinsics.json").read_text())
        solved, truth = np.asarray(record["base_from_camera"]), standin_with_marker.base_from_camera(name)
        error_mm = 1000 * np.linalg.norm(solved[:3, 3] - truth[:3, 3])
        error_deg = np.degrees(Rotation.from_matrix(solved[:3, :3].T @ truth[:3, :3]).magnitude())
        print(f"{name}: {error_mm:.2f} mm, {error_deg:.3f} deg")
        assert error_mm < 5.0 and error_deg < 1.0, (name, error_mm, error_deg)
    np.testing.assert_allclose(standin_with_marker.arm_q(), frames.wrap_to_pi(ARM_RETRACT_Q), atol=0.03)


def test_without_the_marker_calibrate_names_the_camera_and_retracts_the_arm(tmp_path: Path, capsys) -> None:
    standin = Standin(marker=False)
    try:
        poses = tmp_path / "poses.json"
        poses.write_text(json.dumps([[0.0, 1.2, 3.1, -2.4, 0.0, 1.2, 1.57], [0.1, 1.2, 3.1, -2.4, 0.0, 1.2, 1.57]]))
        code = main(standin.arguments(tmp_path) + ["--settle-s", "0.1", "--poses", str(poses)])
        assert code == 2
        assert "homer calibrate: camera 'base1' saw marker 0 in 0 of 2 poses" in capsys.readouterr().err
        np.testing.assert_allclose(standin.arm_q(), frames.wrap_to_pi(ARM_RETRACT_Q), atol=0.03)
        assert not list(tmp_path.glob("*_extrinsics.json"))
    finally:
        standin.close()
