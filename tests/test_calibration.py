"""Camera calibration: marker images rendered by MuJoCo, the eye-to-hand solve, its JSON, ICP and ``calibrate``.

The scene is built from an MJCF string: a camera fixed in the base (the world here) at a known pose,
and a textured plane showing ArUco marker 0, carried by a mocap "gripper" body at a known
``gripper_from_marker`` offset.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import mujoco
import numpy as np
import pytest
from homer.clients.robot.calibrate import MujocoArmKinematics, calibrate, default_poses, load_poses, write_results
from homer.clients.robot.standin_sim import GRIPPER_FROM_MARKER as STANDIN_GRIPPER_FROM_MARKER
from homer.clients.sim.cameras import MUJOCO_FROM_OPENCV, intrinsics_from_fovy, world_from_camera_opencv
from PIL import Image
from scipy.spatial.transform import Rotation

from homer.cli import main
from homer_robot.calibration import (
    MARKER_DICTIONARY,
    MARKER_LENGTH_M,
    MarkerDetection,
    detect_marker,
    icp_point_to_point,
    load_extrinsics,
    marker_corners_m,
    pose_matrix,
    save_extrinsics,
    solve_ax_yb_linear,
    solve_eye_to_hand,
)
from homer_robot.cameras.base import load_base_from_camera
from homer_wbc.robot_model import BASE_CAMERA_FOVY_DEG

HEIGHT, WIDTH, FOVY_DEG = 480, 640, 42.0
MARKER_PX, BORDER_PX = 240, 60  # the printed square and its white margin (the margin is needed to detect it)
PLANE_HALF_M = 0.5 * MARKER_LENGTH_M * (MARKER_PX + 2 * BORDER_PX) / MARKER_PX
CAMERA_POS = np.array([0.15, 0.02, 0.65])
GRIPPER_FROM_MARKER = pose_matrix(np.array([0.2, -0.3, 0.9]), np.array([0.01, -0.02, 0.06]))


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose +z looks from ``position`` at ``target``, -y towards ``up`` (OpenCV camera axes)."""
    z = (target - position) / np.linalg.norm(target - position)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


BASE_FROM_CAMERA = np.eye(4)
BASE_FROM_CAMERA[:3, :3] = look_at(CAMERA_POS, np.array([0.55, 0.0, 0.25]), np.array([0.0, 0.0, 1.0]))
BASE_FROM_CAMERA[:3, 3] = CAMERA_POS
CAMERA2_POS = np.array([0.2, 0.4, 0.6])
CAMERA2_ROTATION = look_at(CAMERA2_POS, np.array([0.6, 0.0, 0.15]), np.array([0.0, 0.0, 1.0]))
BOXES = ((0.75, -0.15, 0.05, 0.08, 0.06, 0.05), (0.85, 0.2, 0.08, 0.05, 0.1, 0.08), (0.6, 0.3, 0.03, 0.1, 0.05, 0.03))
"""(x, y, z, half sizes) of boxes on the floor in both cameras' view: geometry for ICP."""


def wxyz(rotation: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return f"{w} {x} {y} {z}"


class MarkerScene:
    """The base camera and the marker on a mocap gripper; ``render(base_from_gripper)`` -> RGB."""

    def __init__(self, tmp_path: Path) -> None:
        marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), 0, MARKER_PX)
        texture = np.pad(marker, BORDER_PX, constant_values=255)
        texture_path = tmp_path / "marker0.png"
        Image.fromarray(np.repeat(texture[:, :, None], 3, axis=2)).save(texture_path)
        boxes = "".join(
            f'<geom type="box" pos="{x} {y} {z}" size="{a} {b} {c}" rgba="0.8 0.4 0.2 1"/>'
            for x, y, z, a, b, c in BOXES
        )
        camera_quat = wxyz(BASE_FROM_CAMERA[:3, :3] @ MUJOCO_FROM_OPENCV)  # OpenCV axes -> MuJoCo's
        xml = f"""
        <mujoco>
          <visual><global offwidth="{WIDTH}" offheight="{HEIGHT}"/>
            <headlight ambient="0.7 0.7 0.7" diffuse="0.3 0.3 0.3" specular="0 0 0"/></visual>
          <asset>
            <texture name="marker" type="2d" file="{texture_path}"/>
            <material name="marker" texture="marker" texrepeat="1 1" specular="0" shininess="0"/>
          </asset>
          <worldbody>
            <camera name="base_cam" pos="{" ".join(map(str, CAMERA_POS))}" quat="{camera_quat}" fovy="{FOVY_DEG}"/>
            <camera name="base_cam2" pos="{" ".join(map(str, CAMERA2_POS))}"
                    quat="{wxyz(CAMERA2_ROTATION @ MUJOCO_FROM_OPENCV)}" fovy="{FOVY_DEG}"/>
            {boxes}
            <body name="gripper" mocap="true">
              <geom type="box" size="0.01 0.01 0.03" pos="0 0 -0.03" rgba="0.3 0.3 0.3 1"/>
              <body name="marker" pos="{" ".join(map(str, GRIPPER_FROM_MARKER[:3, 3]))}"
                    quat="{wxyz(GRIPPER_FROM_MARKER[:3, :3])}">
                <geom type="plane" size="{PLANE_HALF_M} {PLANE_HALF_M} 0.01" material="marker"/>
              </body>
            </body>
          </worldbody>
        </mujoco>"""
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height=HEIGHT, width=WIDTH)
        self.intrinsics = intrinsics_from_fovy(FOVY_DEG, HEIGHT, WIDTH)

    def render(self, base_from_gripper: np.ndarray, camera: str = "base_cam") -> np.ndarray:
        self.data.mocap_pos[0] = base_from_gripper[:3, 3]
        x, y, z, w = Rotation.from_matrix(base_from_gripper[:3, :3]).as_quat()
        self.data.mocap_quat[0] = [w, x, y, z]
        mujoco.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera)
        return self.renderer.render().copy()

    def base_from_camera(self, camera: str = "base_cam") -> np.ndarray:
        mujoco.mj_forward(self.model, self.data)
        return world_from_camera_opencv(self.data, camera)

    def marker_poses(self, count: int = 8, seed: int = 0) -> list[np.ndarray]:
        """``base_from_marker`` of ``count`` poses near the camera's view centre, each facing it within 30 deg."""
        rng = np.random.default_rng(seed)
        poses = []
        for _ in range(count):
            position = np.array([0.55, 0.0, 0.25]) + rng.uniform(-0.08, 0.08, size=3)
            facing = look_at(CAMERA_POS, position, np.array([0.0, 0.0, 1.0]))  # camera axes at the marker
            face_camera = facing @ np.diag([1.0, -1.0, -1.0])  # marker z back at the camera, y up
            tilt = Rotation.from_rotvec(rng.uniform(-0.5, 0.5, size=3)).as_matrix()
            pose = np.eye(4)
            pose[:3, :3], pose[:3, 3] = face_camera @ tilt, position
            poses.append(pose)
        return poses

    def close(self) -> None:
        self.renderer.close()


def rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory):
    marker_scene = MarkerScene(tmp_path_factory.mktemp("marker"))
    yield marker_scene
    marker_scene.close()


@pytest.fixture(scope="module")
def gripper_poses(scene: MarkerScene) -> list[np.ndarray]:
    return [base_from_marker @ np.linalg.inv(GRIPPER_FROM_MARKER) for base_from_marker in scene.marker_poses()]


def test_the_scene_camera_sits_where_the_test_put_it_in_opencv_axes(scene: MarkerScene) -> None:
    np.testing.assert_allclose(scene.base_from_camera(), BASE_FROM_CAMERA, atol=1e-6)


def test_the_solve_recovers_base_from_camera_within_5_mm_and_1_degree_from_rendered_marker_images(
    scene: MarkerScene, gripper_poses: list[np.ndarray]
) -> None:
    detections = [detect_marker(scene.render(pose), scene.intrinsics) for pose in gripper_poses]
    assert all(d is not None for d in detections)
    solution = solve_eye_to_hand(np.stack(gripper_poses), detections, scene.intrinsics)
    assert np.linalg.norm(solution.base_from_camera[:3, 3] - BASE_FROM_CAMERA[:3, 3]) < 0.005
    assert rotation_error_deg(solution.base_from_camera, BASE_FROM_CAMERA) < 1.0
    assert np.linalg.norm(solution.gripper_from_marker[:3, 3] - GRIPPER_FROM_MARKER[:3, 3]) < 0.005
    assert rotation_error_deg(solution.gripper_from_marker, GRIPPER_FROM_MARKER) < 1.0
    assert solution.reprojection_rms_px < 1.0


def test_extrinsics_survive_a_json_round_trip(scene: MarkerScene, gripper_poses, tmp_path: Path) -> None:
    detections = [detect_marker(scene.render(pose), scene.intrinsics) for pose in gripper_poses[:4]]
    solution = solve_eye_to_hand(np.stack(gripper_poses[:4]), detections, scene.intrinsics)
    path = tmp_path / "base1_extrinsics.json"
    save_extrinsics(path, "base1", solution, extra={"icp_fitness": 0.9})
    camera, base_from_camera, record = load_extrinsics(path)
    assert camera == "base1" and record["icp_fitness"] == 0.9 and "date" in record
    np.testing.assert_array_equal(base_from_camera, solution.base_from_camera)
    np.testing.assert_allclose(load_base_from_camera(path, "base1"), solution.base_from_camera)  # what cameras read
    assert len(json.loads(path.read_text())["translation_residuals_m"]) == 4


def test_fewer_than_three_detections_are_refused_with_a_clear_error(scene: MarkerScene, gripper_poses) -> None:
    detections = [detect_marker(scene.render(pose), scene.intrinsics) for pose in gripper_poses[:2]]
    with pytest.raises(ValueError, match="at least 3 poses"):
        solve_eye_to_hand(np.stack(gripper_poses[:2]), detections, scene.intrinsics)


class StandInArm:
    """tidybot2's arm protocol; it reaches every target at once and reports it wrapped to [-pi, pi)."""

    def __init__(self) -> None:
        self.qpos = np.zeros(7)
        self.actions: list[dict[str, np.ndarray]] = []

    def execute_action(self, action: dict[str, np.ndarray]) -> None:
        self.actions.append(action)
        self.qpos = np.asarray(action["arm_qpos"], dtype=np.float64)

    def get_qpos(self) -> np.ndarray:
        return (self.qpos + np.pi) % (2 * np.pi) - np.pi


class PoseKinematics:
    """A stand-in arm model whose 'joints' are the gripper's pose: (x, y, z, rotation vector, unused)."""

    def base_from_gripper(self, arm_qpos: np.ndarray) -> np.ndarray:
        return pose_matrix(arm_qpos[3:6], arm_qpos[:3])


class SceneCamera:
    """The scene's camera behind the ``read()`` protocol, rendering the gripper where the stand-in arm holds it;
    ``blind_after`` poses on, it sees nothing (a black image)."""

    def __init__(self, scene: MarkerScene, arm: StandInArm, blind_after: int | None = None, camera: str = "base_cam"):
        self.scene, self.arm, self.blind_after, self.reads, self.camera = scene, arm, blind_after, 0, camera

    def read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        self.reads += 1
        rgb = self.scene.render(PoseKinematics().base_from_gripper(self.arm.get_qpos()), self.camera)
        if self.blind_after is not None and self.reads > self.blind_after:
            rgb = np.zeros_like(rgb)
        self.scene.renderer.enable_depth_rendering()
        depth_m = self.scene.renderer.render().astype(np.float32)
        self.scene.renderer.disable_depth_rendering()
        return rgb, depth_m, self.scene.intrinsics


def joint_poses(gripper_poses: list[np.ndarray]) -> list[np.ndarray]:
    return [np.concatenate([p[:3, 3], Rotation.from_matrix(p[:3, :3]).as_rotvec(), [0.0]]) for p in gripper_poses]


def test_calibrate_moves_the_arm_through_every_pose_and_writes_the_extrinsics_and_a_top_view(
    scene: MarkerScene, gripper_poses, tmp_path: Path
) -> None:
    arm = StandInArm()
    poses = joint_poses(gripper_poses)
    result = calibrate(poses, arm, {"base1": SceneCamera(scene, arm)}, PoseKinematics())
    assert len(arm.actions) == len(poses) and result.detections == {"base1": len(poses)}
    written = write_results(result, tmp_path)
    assert [p.name for p in written] == ["base1_extrinsics.json", "fused_cloud_top.png"]
    _, base_from_camera, _ = load_extrinsics(written[0])
    assert np.linalg.norm(base_from_camera[:3, 3] - BASE_FROM_CAMERA[:3, 3]) < 0.005
    top = np.asarray(Image.open(written[1]))
    assert (top != 40).any(axis=2).sum() > 50  # the marker plane and the gripper show from above


def test_calibrate_refines_the_second_camera_by_icp_and_reports_its_fitness(scene, gripper_poses, tmp_path) -> None:
    arm = StandInArm()
    cameras = {"base1": SceneCamera(scene, arm), "base2": SceneCamera(scene, arm, camera="base_cam2")}
    result = calibrate(joint_poses(gripper_poses), arm, cameras, PoseKinematics(), icp=True)
    assert result.detections["base2"] >= 3 and result.icp.fitness > 0.5
    written = write_results(result, tmp_path)
    _, base_from_camera2, record = load_extrinsics(written[1])
    assert record["icp_fitness"] == result.icp.fitness and record["icp_applied"]
    np.testing.assert_allclose(record["base_from_camera_before_icp"], result.base_from_camera_before_icp)
    truth = scene.base_from_camera("base_cam2")
    assert np.linalg.norm(base_from_camera2[:3, 3] - truth[:3, 3]) < 0.005
    assert rotation_error_deg(base_from_camera2, truth) < 1.0


def test_an_icp_correction_larger_than_a_refinement_is_reported_and_not_applied(scene, gripper_poses, tmp_path) -> None:
    arm = StandInArm()
    cameras = {"base1": SceneCamera(scene, arm), "base2": SceneCamera(scene, arm, camera="base_cam2")}
    poses = joint_poses(gripper_poses)
    marker_only = calibrate(poses, arm, cameras, PoseKinematics())
    bounded = calibrate(poses, arm, cameras, PoseKinematics(), icp=True, icp_max_correction=(0.0, 0.0))
    assert bounded.icp is not None and not bounded.icp_applied and "more than a refinement" in bounded.icp_rejected
    np.testing.assert_array_equal(
        bounded.solutions["base2"].base_from_camera, marker_only.solutions["base2"].base_from_camera
    )
    _, _, record = load_extrinsics(write_results(bounded, tmp_path)[1])
    assert record["icp_applied"] is False and "more than a refinement" in record["icp_rejected"]


def test_calibrate_names_the_camera_that_saw_the_marker_in_fewer_than_three_poses(scene, gripper_poses) -> None:
    arm = StandInArm()
    with pytest.raises(ValueError, match="camera 'base2' saw marker 0 in 2 of 4 poses"):
        calibrate(joint_poses(gripper_poses[:4]), arm, {"base2": SceneCamera(scene, arm, 2)}, PoseKinematics())


def test_icp_recovers_a_small_rigid_offset_between_two_clouds() -> None:
    rng = np.random.default_rng(3)
    floor = np.column_stack([rng.uniform(0, 0.6, 3000), rng.uniform(-0.3, 0.3, 3000), np.zeros(3000)])
    wall = np.column_stack([np.full(1500, 0.6), rng.uniform(-0.3, 0.3, 1500), rng.uniform(0, 0.4, 1500)])
    side = np.column_stack([rng.uniform(0, 0.6, 1500), np.full(1500, 0.3), rng.uniform(0, 0.4, 1500)])
    box = np.column_stack([rng.uniform(0.2, 0.3, 800), rng.uniform(-0.1, 0.0, 800), rng.uniform(0, 0.1, 800)])
    target = np.vstack([floor, wall, side, box])
    offset = pose_matrix(np.radians([0.8, -0.5, 1.5]), np.array([0.008, -0.006, 0.004]))
    source = (target - offset[:3, 3]) @ offset[:3, :3]  # offset^-1 applied: ICP must find target_from_source = offset
    result = icp_point_to_point(source, target, max_distance_m=0.03)
    assert np.linalg.norm(result.target_from_source[:3, 3] - offset[:3, 3]) < 0.001
    assert rotation_error_deg(result.target_from_source, offset) < 0.05
    assert result.fitness > 0.99 and result.inlier_rmse_m < 0.001


def test_homer_calibrate_without_cameras_says_what_to_pass(capsys) -> None:
    assert main(["calibrate"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("homer calibrate: no cameras") and "--cameras" in error and "base1=realsense:" in error


def test_homer_calibrate_names_the_arm_server_it_cannot_reach(capsys, monkeypatch) -> None:
    monkeypatch.setenv("HOMER_RPC_AUTHKEY", "test key")
    with socket.socket() as probe:  # a port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    assert main(["calibrate", "--cameras", "base1=standin:1", "--arm-server", f"127.0.0.1:{port}"]) == 2
    error = capsys.readouterr().err
    assert error.startswith("homer calibrate: ") and f"127.0.0.1:{port}" in error


def test_homer_calibrate_without_the_authkey_names_the_variable(capsys, monkeypatch) -> None:
    monkeypatch.delenv("HOMER_RPC_AUTHKEY", raising=False)
    assert main(["calibrate", "--cameras", "base1=standin:1"]) == 2
    assert "HOMER_RPC_AUTHKEY" in capsys.readouterr().err


def test_the_default_poses_show_the_marker_face_on_inside_both_base_cameras_views() -> None:
    poses = default_poses()
    assert len(poses) >= 8 and all(q.shape == (7,) for q in poses)
    kinematics = MujocoArmKinematics()
    mujoco.mj_forward(kinematics.model, kinematics.data)  # the cameras ride the base, at the origin
    base_from_marker = [kinematics.base_from_gripper(q) @ STANDIN_GRIPPER_FROM_MARKER for q in poses]
    centres = np.stack([pose[:3, 3] for pose in base_from_marker])
    distances = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    assert distances[~np.eye(len(poses), dtype=bool)].min() > 0.01  # distinct places
    for name in ("base1", "base2"):
        base_from_camera = world_from_camera_opencv(kinematics.data, name)
        intrinsics = intrinsics_from_fovy(BASE_CAMERA_FOVY_DEG, HEIGHT, WIDTH)
        for pose in base_from_marker:
            corners = np.hstack([marker_corners_m(), np.ones((4, 1))]) @ pose.T
            camera_points = (corners[:, :3] - base_from_camera[:3, 3]) @ base_from_camera[:3, :3]
            pixels = camera_points[:, :2] / camera_points[:, 2:] * intrinsics[[0, 1], [0, 1]] + intrinsics[:2, 2]
            assert (camera_points[:, 2] > 0.2).all() and (pixels > 40).all(), name
            assert (pixels < [WIDTH - 40, HEIGHT - 40]).all(), name
            to_camera = base_from_camera[:3, 3] - pose[:3, 3]
            facing = np.degrees(np.arccos(pose[:3, 2] @ to_camera / np.linalg.norm(to_camera)))
            assert facing < 50.0, (name, facing)  # the printed face towards the camera


def test_a_poses_file_that_is_not_a_list_of_seven_joint_poses_is_refused(tmp_path: Path, capsys) -> None:
    path = tmp_path / "poses.json"
    path.write_text(json.dumps([[0.0] * 6]))
    with pytest.raises(ValueError, match="7-joint"):
        load_poses(path)
    assert main(["calibrate", "--poses", str(path)]) == 2
    assert "7-joint" in capsys.readouterr().err
    path.write_text(json.dumps({"poses": 3}))
    with pytest.raises(ValueError, match="7-joint"):
        load_poses(path)


def test_the_closed_form_agrees_with_opencvs_robot_world_hand_eye_on_the_same_detections(
    scene: MarkerScene, gripper_poses: list[np.ndarray]
) -> None:
    # OpenCV solves cam_T_world_i = cam_T_gripper gripper_T_base_i base_T_world; here its "cam" is the
    # marker and its "world" the base camera: marker_from_camera_i = Y^-1 gripper_from_base_i X.
    detections = [detect_marker(scene.render(pose), scene.intrinsics) for pose in gripper_poses]
    camera_from_marker = np.stack([d.camera_from_marker for d in detections])
    marker_from_camera = np.linalg.inv(camera_from_marker)
    gripper_from_base = np.linalg.inv(np.stack(gripper_poses))
    camera_from_base_r, camera_from_base_t, marker_from_gripper_r, _ = cv2.calibrateRobotWorldHandEye(
        [m[:3, :3].copy() for m in marker_from_camera], [m[:3, 3:].copy() for m in marker_from_camera],
        [g[:3, :3].copy() for g in gripper_from_base], [g[:3, 3:].copy() for g in gripper_from_base],
    )  # fmt: skip
    opencv = np.eye(4)
    opencv[:3, :3], opencv[:3, 3] = camera_from_base_r, camera_from_base_t.ravel()
    base_from_camera, gripper_from_marker = solve_ax_yb_linear(np.stack(gripper_poses), camera_from_marker)
    # Both are linear (Kronecker) solves of the same equations: the rotations match, the translations nearly.
    assert np.linalg.norm(base_from_camera[:3, 3] - np.linalg.inv(opencv)[:3, 3]) < 0.005
    assert rotation_error_deg(base_from_camera, np.linalg.inv(opencv)) < 0.1
    assert rotation_error_deg(gripper_from_marker[:3, :3].T, marker_from_gripper_r) < 0.1


def test_one_corner_detected_12_px_off_moves_base_from_camera_less_than_5_mm_and_1_degree(
    scene: MarkerScene, gripper_poses: list[np.ndarray]
) -> None:
    detections = [detect_marker(scene.render(pose), scene.intrinsics) for pose in gripper_poses]
    off = detections[2]
    detections[2] = MarkerDetection(
        off.corners_px + np.array([[12.0, -8.0], [0, 0], [0, 0], [0, 0]]), off.camera_from_marker
    )
    solution = solve_eye_to_hand(np.stack(gripper_poses), detections, scene.intrinsics)
    assert np.linalg.norm(solution.base_from_camera[:3, 3] - BASE_FROM_CAMERA[:3, 3]) < 0.005
    assert rotation_error_deg(solution.base_from_camera, BASE_FROM_CAMERA) < 1.0
