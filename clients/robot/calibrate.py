"""``homer calibrate``: the base cameras' extrinsics from an ArUco marker held in the gripper.

For each arm joint pose: command the arm, read every camera, detect the marker; then solve
``base_from_gripper_i @ gripper_from_marker = base_from_camera @ camera_from_marker_i`` per camera
(``homer_robot.calibration``), optionally refine the second camera against the first by ICP, write
``<camera>_extrinsics.json`` and ``fused_cloud_top.png`` (the fused cloud seen from above).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.managers import RemoteError
from pathlib import Path
from typing import Any, Protocol

import mujoco
import numpy as np
from homer.clients.robot.calibrate_robot import connect_robot
from PIL import Image

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_robot.cameras.pointcloud import ARM_MOUNT_FROM_BASE, BASE_FROM_ARM_MOUNT, HOMER_CROP_BOX
from homer_wbc.robot_model import ARM_JOINTS, ARM_RETRACT_Q, EE_SITE, TIDYBOT_ARM_MOUNT, build_robot_spec

log = logging.getLogger(__name__)

TOP_VIEW_PX_PER_M = 400


class Arm(Protocol):
    """tidybot2's arm (HoMeR's joint-target extension): ``{'arm_qpos': (7,), 'gripper_pos': (1,)}``."""

    def execute_action(self, action: dict[str, np.ndarray]) -> None: ...
    def get_qpos(self) -> np.ndarray: ...


class Camera(Protocol):
    def read(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """``(rgb (H, W, 3) uint8, depth_m (H, W) float32 or None, intrinsics (3, 3))``."""
        ...


class ArmKinematics(Protocol):
    def base_from_gripper(self, arm_qpos: np.ndarray) -> np.ndarray:
        """(4, 4) pose of the gripper in the base frame for 7 arm joint angles (rad)."""
        ...


class MujocoArmKinematics:
    """``base_from_gripper`` from the project's TidyBot++ model (``homer_wbc``): ``pinch_site`` in ``base_link``."""

    def __init__(self) -> None:
        self.model = build_robot_spec(floor=False, keyframes=False, arm_mount=TIDYBOT_ARM_MOUNT).compile()
        self.data = mujoco.MjData(self.model)
        self._qpos_index = [self.model.joint(name).qposadr[0] for name in ARM_JOINTS]

    def base_from_gripper(self, arm_qpos: np.ndarray) -> np.ndarray:
        self.data.qpos[:] = 0.0  # the base at the origin: world = base_link
        self.data.qpos[self._qpos_index] = np.asarray(arm_qpos, dtype=np.float64)
        mujoco.mj_kinematics(self.model, self.data)
        transform = np.eye(4)
        transform[:3, :3] = self.data.site(EE_SITE).xmat.reshape(3, 3)
        transform[:3, 3] = self.data.site(EE_SITE).xpos
        return transform


DEFAULT_POSES = np.array([
    (0.0003, 1.2056, 3.1479, -2.4491, 0.0066, 1.2113, 1.5667),
    (0.2369, 1.2221, 3.0764, -2.3149, 0.1533, 0.9727, 1.7830),
    (0.0038, 1.2746, 3.0650, -2.4208, -0.0063, 1.3409, 1.5089),
    (0.3625, 1.0246, 2.9830, -2.3269, 0.1711, 0.7954, 1.7685),
    (0.1111, 1.3065, 3.1216, -2.4209, 0.0844, 1.2030, 1.6686),
    (0.1575, 1.1297, 3.0865, -2.4810, 0.1037, 1.2517, 1.6965),
    (0.0498, 1.3309, 3.1299, -2.3358, 0.0290, 1.2668, 1.5664),
    (-0.1694, 1.0196, 3.1649, -2.4923, -0.0779, 1.0364, 1.4394),
    (-0.0326, 1.3082, 3.2009, -2.4039, -0.0253, 1.3446, 1.5508),
    (0.0326, 1.3198, 3.1640, -2.4812, -0.0146, 1.4152, 1.4979),
    (0.0645, 1.3650, 3.1832, -2.4030, 0.0397, 1.3428, 1.6249),
    (-0.1504, 1.2110, 3.1727, -2.5007, -0.0374, 1.1856, 1.5407),
])  # fmt: skip
"""Arm joint poses (rad) that show a marker at ``GRIPPER_FROM_MARKER`` to both base cameras: inverse
kinematics of ``MujocoArmKinematics`` for the marker's centre within 5 cm of (0.62, 0, 0.40) m in the base
frame, its face tilted 50 degrees up from facing straight back (-x), turned by up to 0.1 rad about each axis
(as HoMeR's calib_scripts/move_calib.py samples around its reference)."""


def default_poses() -> list[np.ndarray]:
    """``DEFAULT_POSES`` as a list of (7,) arrays."""
    return [q.copy() for q in DEFAULT_POSES]


def load_poses(path: str | Path) -> list[np.ndarray]:
    """A JSON list of 7-joint arm poses (rad)."""
    data = json.loads(Path(path).read_text())
    poses = [np.asarray(q, dtype=np.float64) for q in data] if isinstance(data, list) else []
    if not poses or any(q.shape != (7,) for q in poses):
        raise ValueError(f"{path}: expected a JSON list of 7-joint arm poses")
    return poses


def move_arm(arm: Arm, arm_qpos: np.ndarray, gripper_pos: float, tolerance_rad: float, timeout_s: float) -> None:
    """Command the joint target (sent as ``qpos % 2 pi``, as HoMeR does) every 50 ms, as a policy streams
    it (tidybot2's arm holds still 0.25 s after the last command), until the arm is there."""
    target = np.asarray(arm_qpos, dtype=np.float64)
    action = {"arm_qpos": np.mod(target, 2 * math.pi), "gripper_pos": np.array([gripper_pos])}
    deadline = time.monotonic() + timeout_s
    while True:
        arm.execute_action(action)
        error = np.abs((np.asarray(arm.get_qpos()) - target + math.pi) % (2 * math.pi) - math.pi)
        if error.max() <= tolerance_rad:
            return
        if time.monotonic() > deadline:
            raise TimeoutError(f"the arm did not reach {np.round(target, 3).tolist()} (error {error.max():.3f} rad)")
        time.sleep(0.05)


def read_while_still(
    arm: Arm, cameras: Mapping[str, Camera], still_rad: float = 1e-3, timeout_s: float = 20.0
) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray | None, np.ndarray]]]:
    """The arm's 7 joint angles (rad) and one frame per camera, read again until the joints moved at most
    ``still_rad`` while the cameras were read (so the frames show the arm where the angles put it)."""
    deadline = time.monotonic() + timeout_s
    while True:
        before = np.asarray(arm.get_qpos(), dtype=np.float64)
        readings = {name: camera.read() for name, camera in cameras.items()}
        after = np.asarray(arm.get_qpos(), dtype=np.float64)
        moved = float(np.abs((after - before + math.pi) % (2 * math.pi) - math.pi).max())
        if moved <= still_rad:
            return after, readings
        if time.monotonic() > deadline:
            raise TimeoutError(f"the arm did not hold still while the cameras were read (it moved {moved:.4f} rad)")


@dataclass
class CalibrationResult:
    """Per camera: the solution (``homer_robot.calibration.EyeToHandSolution``), the detection count and
    its last frame; ``icp``: the ICP of the second camera's cloud onto the first's, if run
    (``homer_robot.calibration.IcpResult``), applied to the second camera's solution when ``icp_applied``."""

    solutions: dict[str, Any]
    detections: dict[str, int]
    frames: dict[str, tuple[np.ndarray, np.ndarray | None, np.ndarray]] = field(repr=False)
    icp: Any = None
    icp_applied: bool = False
    icp_rejected: str = ""  # why the ICP was not applied, if it ran
    base_from_camera_before_icp: np.ndarray | None = None


def calibrate(
    poses: Sequence[np.ndarray],
    arm: Arm,
    cameras: Mapping[str, Camera],
    robot_model: ArmKinematics,
    *,
    marker_length_m: float = 0.05,
    gripper_pos: float = 1.0,
    settle_s: float = 0.0,
    tolerance_rad: float = 0.02,
    timeout_s: float = 20.0,
    icp: bool = False,
    icp_min_fitness: float = 0.5,
    icp_max_correction: tuple[float, float] = (0.01, 2.0),
) -> CalibrationResult:
    """Move through ``poses``, detect the marker in every camera at each, solve each camera's extrinsics.

    With ``icp``, the second camera's cloud (from its last frame) is aligned to the first's and, where at
    least ``icp_min_fitness`` of its points found a partner and the correction is a refinement (within
    ``icp_max_correction`` = (metres, degrees): ICP slides along a scene that is mostly one plane), its
    ``base_from_camera`` becomes ``target_from_source @ base_from_camera``. Raises ``ValueError`` naming
    the camera when it saw the marker in fewer than 3 poses.
    """
    # cv2 is the robot extra: `homer --help` and every other command run without it.
    from homer_robot import calibration

    gripper_poses: dict[str, list[np.ndarray]] = {name: [] for name in cameras}
    detections: dict[str, list[Any]] = {name: [] for name in cameras}
    frames: dict[str, tuple[np.ndarray, np.ndarray | None, np.ndarray]] = {}
    for index, arm_qpos in enumerate(poses):
        move_arm(arm, arm_qpos, gripper_pos, tolerance_rad, timeout_s)
        time.sleep(settle_s)
        measured_qpos, readings = read_while_still(arm, cameras, timeout_s=timeout_s)
        base_from_gripper = robot_model.base_from_gripper(measured_qpos)
        for name in cameras:
            frames[name] = readings[name]
            detection = calibration.detect_marker(frames[name][0], frames[name][2], marker_length_m)
            log.info("pose %d, camera %s: marker %s", index, name, "seen" if detection else "not seen")
            if detection is not None:
                gripper_poses[name].append(base_from_gripper)
                detections[name].append(detection)
    solutions = {}
    for name in cameras:
        if len(detections[name]) < calibration.MIN_POSES:
            raise ValueError(
                f"camera {name!r} saw marker {calibration.MARKER_ID} in {len(detections[name])} of {len(poses)} "
                f"poses; calibration needs at least {calibration.MIN_POSES}: choose poses that face it"
            )
        intrinsics = frames[name][2]
        solutions[name] = calibration.solve_eye_to_hand(
            np.stack(gripper_poses[name]), detections[name], intrinsics, marker_length_m
        )
    result = CalibrationResult(solutions, {name: len(d) for name, d in detections.items()}, frames)
    names = list(cameras)
    if icp and len(names) >= 2:
        first, second = (points_in_base(frames[n], solutions[n].base_from_camera)[0] for n in names[:2])
        result.icp = calibration.icp_point_to_point(second, first)
        correction = result.icp.target_from_source
        shift_m = float(np.linalg.norm(correction[:3, 3]))
        turn_deg = math.degrees(math.acos(np.clip((np.trace(correction[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
        if result.icp.fitness < icp_min_fitness:
            result.icp_rejected = f"fitness {result.icp.fitness:.3f} < {icp_min_fitness}"
        elif shift_m > icp_max_correction[0] or turn_deg > icp_max_correction[1]:
            result.icp_rejected = (
                f"a correction of {1000 * shift_m:.1f} mm / {turn_deg:.2f} deg is more than a refinement "
                f"({1000 * icp_max_correction[0]:.0f} mm / {icp_max_correction[1]:g} deg)"
            )
        result.icp_applied = not result.icp_rejected
        log.info(
            "ICP of %s onto %s: fitness %.3f, correction %.1f mm / %.2f deg: %s",
            names[1],
            names[0],
            result.icp.fitness,
            1000 * shift_m,
            turn_deg,
            "applied" if result.icp_applied else f"not applied ({result.icp_rejected})",
        )
        if result.icp_applied:
            solution = solutions[names[1]]
            result.base_from_camera_before_icp = solution.base_from_camera
            refined = result.icp.target_from_source @ solution.base_from_camera
            solutions[names[1]] = dataclasses.replace(solution, base_from_camera=refined)
    return result


def points_in_base(
    frame: tuple[np.ndarray, np.ndarray | None, np.ndarray], base_from_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) base-frame points and (N, 3) uint8 colours of a frame's valid depth inside HoMeR's crop box."""
    rgb, depth_m, intrinsics = frame
    if depth_m is None:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    rows, cols = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
    z = depth_m[rows, cols].astype(np.float64)
    camera_points = np.stack(
        [(cols - intrinsics[0, 2]) * z / intrinsics[0, 0], (rows - intrinsics[1, 2]) * z / intrinsics[1, 1], z], axis=1
    )
    points = camera_points @ base_from_camera[:3, :3].T + base_from_camera[:3, 3]
    keep = HOMER_CROP_BOX.mask(points @ ARM_MOUNT_FROM_BASE[:3, :3].T + ARM_MOUNT_FROM_BASE[:3, 3])
    return points[keep], rgb[rows[keep], cols[keep]]


def top_view(points_base: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """(H, W, 3) picture of the crop box from above: +x (forward) up the image, +y (left) to the left; the
    highest point wins each pixel."""
    x_range = np.array(HOMER_CROP_BOX.x_m) + BASE_FROM_ARM_MOUNT[0, 3]
    y_range = np.array(HOMER_CROP_BOX.y_m) + BASE_FROM_ARM_MOUNT[1, 3]
    height = int(round((x_range[1] - x_range[0]) * TOP_VIEW_PX_PER_M))
    width = int(round((y_range[1] - y_range[0]) * TOP_VIEW_PX_PER_M))
    image = np.full((height, width, 3), 40, dtype=np.uint8)
    order = np.argsort(points_base[:, 2])  # low first, so the highest point is written last
    rows = ((x_range[1] - points_base[order, 0]) * TOP_VIEW_PX_PER_M).astype(int).clip(0, height - 1)
    cols = ((y_range[1] - points_base[order, 1]) * TOP_VIEW_PX_PER_M).astype(int).clip(0, width - 1)
    image[rows, cols] = colors[order]
    return image


def write_results(result: CalibrationResult, out_dir: str | Path) -> list[Path]:
    """``<camera>_extrinsics.json`` per camera (the second with the ICP's fitness) and ``fused_cloud_top.png``."""
    from homer_robot import calibration  # cv2, the robot extra (as in calibrate)

    out_dir = Path(out_dir)
    written = []
    names = list(result.solutions)
    for index, name in enumerate(names):
        extra: dict[str, Any] = {}
        if index == 1 and result.icp is not None:
            extra = {"icp_fitness": result.icp.fitness, "icp_inlier_rmse_m": result.icp.inlier_rmse_m}
            extra["icp_applied"] = result.icp_applied
            if result.icp_rejected:
                extra["icp_rejected"] = result.icp_rejected
            if result.base_from_camera_before_icp is not None:
                extra["base_from_camera_before_icp"] = result.base_from_camera_before_icp.tolist()
        written.append(out_dir / f"{name}_extrinsics.json")
        calibration.save_extrinsics(written[-1], name, result.solutions[name], extra=extra)
    clouds = [points_in_base(result.frames[n], result.solutions[n].base_from_camera) for n in names]
    points = np.concatenate([c[0] for c in clouds])
    colors = np.concatenate([c[1] for c in clouds])
    written.append(out_dir / "fused_cloud_top.png")
    Image.fromarray(top_view(points, colors)).save(written[-1])
    return written


@dataclass(frozen=True)
class CalibrateConfig:
    """The robot ``homer calibrate`` drives, what it moves through, and where it writes."""

    cameras: str = field(default="", metadata=option(metavar="SPEC"))
    """base cameras to calibrate, NAME=KIND:ARG[,...] as homer run --cameras (base1=realsense:SERIAL1,
    base2=realsense:SERIAL2; base1=standin:50002,... on the stand-in); the second is ICP-refined against the first"""
    arm_server: str = field(default="localhost:50001", metadata=option(metavar="HOST:PORT"))
    """tidybot2's arm server (the authkey from HOMER_RPC_AUTHKEY)"""
    out: Path = field(default=Path("calib"), metadata=option(metavar="DIR"))
    """directory for <camera>_extrinsics.json and fused_cloud_top.png"""
    poses: Path | None = field(default=None, metadata=option(metavar="JSON"))
    """JSON list of 7-joint arm poses (rad); default: 12 poses that show the marker to both base cameras"""
    marker_length_m: float = 0.05
    """side of the printed ArUco marker (id 0, DICT_4X4_50)"""
    gripper_pos: float = 1.0
    """gripper command holding the marker (0 open, 1 closed)"""
    settle_s: float = 0.5
    """wait after each move before reading the cameras"""
    icp: bool = True
    """refine the second camera against the first by ICP of their point clouds"""
    icp_min_fitness: float = 0.5
    """apply the ICP only when this share of the second cloud's points found a partner"""
    icp_max_correction_mm: float = field(default=10.0, metadata=option(metavar="MM"))
    """apply the ICP only when it moves the second camera by at most this"""
    icp_max_correction_deg: float = field(default=2.0, metadata=option(metavar="DEG"))
    """apply the ICP only when it turns the second camera by at most this"""


ROBOT_ERRORS = (ValueError, RuntimeError, OSError, EOFError, RemoteError)
"""What a bad setting, a server that is down or refuses the authkey, or a camera that fails raises."""


def retract(arm: Arm, gripper_pos: float) -> bool:
    """Move the arm to ``ARM_RETRACT_Q``, still holding the marker; False (the error printed) if it fails."""
    try:
        move_arm(arm, ARM_RETRACT_Q, gripper_pos, tolerance_rad=0.02, timeout_s=20.0)
    except ROBOT_ERRORS as exc:
        print(f"homer calibrate: retracting the arm: {exc}", file=sys.stderr)
        return False
    return True


def run(config: CalibrateConfig) -> int:
    """Calibrate on the robot; 0 on success, 2 (the error printed) when the settings are bad, the robot
    cannot be reached or a camera saw too little of the marker. The arm retracts after the last pose."""
    try:
        poses = load_poses(config.poses) if config.poses is not None else default_poses()
        robot = connect_robot(config.arm_server, config.cameras)
    except ROBOT_ERRORS as exc:
        print(f"homer calibrate: {exc}", file=sys.stderr)
        return 2
    written: list[Path] = []
    try:
        result = calibrate(
            poses, robot.arm, robot.cameras, MujocoArmKinematics(), marker_length_m=config.marker_length_m,
            gripper_pos=config.gripper_pos, settle_s=config.settle_s, icp=config.icp,
            icp_min_fitness=config.icp_min_fitness,
            icp_max_correction=(config.icp_max_correction_mm / 1000.0, config.icp_max_correction_deg),
        )  # fmt: skip
        written = write_results(result, config.out)
    except ROBOT_ERRORS as exc:
        print(f"homer calibrate: {exc}", file=sys.stderr)
    finally:
        retracted = retract(robot.arm, config.gripper_pos)
        robot.close()
    for path in written:
        print(path)
    return 0 if written and retracted else 2


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "calibrate",
        help="base-camera extrinsics from an ArUco marker held in the gripper (the robot or its stand-in)",
        description="Move the arm through joint poses holding ArUco marker 0 (50 mm, DICT_4X4_50), solve each "
        "base camera's base_from_camera, write one JSON per camera and a top view of the fused cloud.",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, CalibrateConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(CalibrateConfig, args)))
