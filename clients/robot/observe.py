"""The agent's observation on the real robot: camera frames plus the WBC's measured state, time-stamped.

World is the WBC's: the base frame at ``StartEpisode`` (``homer_robot.frames.world_from_odom_at_episode_start``),
as the robot server solves ``Track`` targets in it. The end-effector pose is forward kinematics of the
project's robot model (``homer_wbc.robot_model``); the point cloud fuses the base RGB-D cameras
(``homer_robot.cameras.fuse_point_cloud``, world frame) and is sampled to the policy's ``num_points``
as in the simulator, cropped to HoMeR's box (``--crop homer``) or the simulator's workspace (``sim``).
Proprioception is the state the WBC measured at the last ``Track`` (or ``StartEpisode``): about one
period old. A frame older than ``max_frame_age_s`` raises :class:`StaleFrameError`.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np
from homer.clients.sim.cameras import intrinsics_from_fovy, world_from_camera_opencv
from homer.clients.sim.pointcloud import sample_point_cloud
from homer_client.geometry import matrix_to_quat, pose_to_matrix
from homer_client.vocabulary import Observation, ObsKey
from homer_client.wbc import RobotState
from PIL import Image

from homer_robot import frames
from homer_robot.cameras.base import Camera, CameraError, CameraFrame
from homer_robot.cameras.pointcloud import HOMER_CROP_BOX, CropBox, fuse_point_cloud
from homer_robot.frames import ARM_X_OFFSET_M, BASE_HEIGHT_M
from homer_wbc.robot_model import (
    CONTROLLED_JOINTS,
    EE_SITE,
    RETRACT_Q,
    TIDYBOT_ARM_MOUNT,
    WRIST_CAMERA_FOVY_DEG,
    ArmMount,
    build_robot_spec,
)

POINT_CLOUD_CAMERAS: tuple[str, ...] = ("base1", "base2")  # the simulator's (clients/sim/env.py)

SIM_CROP_BOX = CropBox(
    x_m=(-0.6 - ARM_X_OFFSET_M, 2.5 - ARM_X_OFFSET_M),
    y_m=(-1.5, 1.5),
    z_m=(0.02 - BASE_HEIGHT_M, 2.0 - BASE_HEIGHT_M),
    max_depth_m=5.0,
)
"""The simulator's workspace crop (``EnvConfig``: base-frame x, y; height 0.02-2 m; depth 5 m) as an
arm-mount box: for policies trained in simulation, and the stand-in robot's scenes (objects on the floor)."""
CROP_BOXES: dict[str, CropBox] = {"homer": HOMER_CROP_BOX, "sim": SIM_CROP_BOX}


class StaleFrameError(CameraError):
    """A camera's newest frame is older than the limit: the robot must hold."""


@dataclass(frozen=True)
class ObserveConfig:
    """How frames become an observation."""

    image_hw: tuple[int, int] = (128, 128)  # every image (and depth) resized to this (H, W)
    num_points: int = 1024  # the policy's point count (farthest-point sampled)
    max_frame_age_s: float = 0.25  # an older frame is stale
    point_cloud_cameras: tuple[str, ...] = POINT_CLOUD_CAMERAS
    crop_box_arm_mount: CropBox = HOMER_CROP_BOX  # the real robot's; SIM_CROP_BOX for simulated scenes
    read_timeout_s: float = 1.0  # a camera's first frame may take this long
    cameras: tuple[str, ...] = ("base1", "base2", "wrist")  # the observation's cameras (the dense policy's)


@dataclass(frozen=True)
class TimedObservation:
    """An observation, the monotonic time it was taken and each frame's age then (s)."""

    obs: Observation
    timestamp_s: float
    frame_ages_s: dict[str, float]


class RobotKinematics:
    """Forward kinematics of the project's TidyBot++ model, its arm at ``arm_mount`` (TidyBot++'s by
    default): the pinch site and the model's cameras."""

    def __init__(self, arm_mount: ArmMount = TIDYBOT_ARM_MOUNT) -> None:
        self.model = build_robot_spec(floor=False, keyframes=False, arm_mount=arm_mount).compile()
        self.data = mujoco.MjData(self.model)
        self._qpos_index = np.array([self.model.joint(name).qposadr[0] for name in CONTROLLED_JOINTS])
        self.camera_names = {self.model.camera(i).name for i in range(self.model.ncam)}

    def update(self, q: np.ndarray) -> None:
        """Set the (10,) controlled joints (base x, y, theta in the world, then the arm) and run kinematics."""
        self.data.qpos[:] = 0.0
        self.data.qpos[self._qpos_index] = np.asarray(q, np.float64)
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)  # camera poses (mj_kinematics leaves them)

    def ee_pose_world(self) -> np.ndarray:
        """(7,) pinch-site pose, world, at the last :meth:`update`."""
        site = self.data.site(EE_SITE)
        return np.concatenate([site.xpos, matrix_to_quat(site.xmat.reshape(3, 3))])

    def world_from_camera(self, camera: str) -> np.ndarray:
        """(4, 4) OpenCV-axes pose of a model camera (the wrist camera rides the arm)."""
        return world_from_camera_opencv(self.data, camera)


def resize_frame(
    frame: CameraFrame, image_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(rgb, depth_m, intrinsics) of ``frame`` at ``image_hw``: bilinear colour, nearest depth, K scaled
    about pixel centres (``u' + 0.5 = (u + 0.5) * W' / W``)."""
    height, width = image_hw
    h0, w0 = frame.rgb.shape[:2]
    if (h0, w0) == (height, width):
        return frame.rgb, frame.depth_m, frame.intrinsics
    rgb = np.asarray(Image.fromarray(frame.rgb).resize((width, height), Image.BILINEAR))
    depth = None
    if frame.depth_m is not None:
        depth = np.asarray(Image.fromarray(frame.depth_m).resize((width, height), Image.NEAREST), np.float32)
    intrinsics = None
    if frame.intrinsics is not None:
        sx, sy = width / w0, height / h0
        intrinsics = frame.intrinsics.copy()
        intrinsics[0, 0], intrinsics[1, 1] = intrinsics[0, 0] * sx, intrinsics[1, 1] * sy
        intrinsics[0, 2] = (intrinsics[0, 2] + 0.5) * sx - 0.5
        intrinsics[1, 2] = (intrinsics[1, 2] + 0.5) * sy - 0.5
    return rgb, depth, intrinsics


class RobotObserver:
    """Builds observations from ``cameras`` (by name) and measured robot states."""

    def __init__(
        self, cameras: Mapping[str, Camera], config: ObserveConfig, kinematics: RobotKinematics | None = None
    ) -> None:
        self.cameras = dict(cameras)
        self.config = config
        missing = [name for name in self._needed() if name not in cameras]
        if missing:
            raise CameraError(f"no camera named {missing} (--cameras); the observation needs {self._needed()}")
        self.kinematics = kinematics or RobotKinematics()
        self.world_from_odom = np.eye(4)
        self._model_arm_q = RETRACT_Q[3:].copy()

    def start_episode(self, measured: RobotState) -> None:
        """Fix the world at the base's pose now, as the WBC server does at ``StartEpisode``."""
        self.world_from_odom = frames.world_from_odom_at_episode_start(measured.base_pose_odom)
        self._model_arm_q = RETRACT_Q[3:].copy()

    def read_frames(self, now_s: float | None = None) -> tuple[dict[str, CameraFrame], dict[str, float]]:
        """Each camera's newest frame and its age; :class:`StaleFrameError` naming the stale ones."""
        frames_by_name = {name: self.cameras[name].read(self.config.read_timeout_s) for name in self._needed()}
        now_s = time.monotonic() if now_s is None else now_s
        ages = {name: frame.age_s(now_s) for name, frame in frames_by_name.items()}
        stale = {name: age for name, age in ages.items() if age > self.config.max_frame_age_s}
        if stale:
            listed = ", ".join(f"{name} {age:.3f} s old" for name, age in stale.items())
            raise StaleFrameError(f"stale camera frame ({listed}; limit {self.config.max_frame_age_s:g} s)")
        return frames_by_name, ages

    def _needed(self) -> list[str]:
        return list(dict.fromkeys([*self.config.cameras, *self.config.point_cloud_cameras]))

    def observe(self, measured: RobotState, step: int, now_s: float | None = None) -> TimedObservation:
        """The observation at ``step``: frames read now, proprioception from ``measured``."""
        frames_by_name, ages = self.read_frames(now_s)
        stamp = time.monotonic() if now_s is None else now_s
        base_pose_world = frames.base_pose_world_from_odom(measured.base_pose_odom, self.world_from_odom)
        self._model_arm_q = frames.arm_q_to_model(measured.arm_q, self._model_arm_q)
        q = np.concatenate([base_pose_world, self._model_arm_q])
        self.kinematics.update(q)
        ee_pose_world = self.kinematics.ee_pose_world()
        world_from_base = frames.planar_pose_to_matrix(base_pose_world)
        base_from_ee = np.linalg.inv(world_from_base) @ pose_to_matrix(ee_pose_world[:3], ee_pose_world[3:])
        obs: Observation = {
            ObsKey.EE_POSE_WORLD: ee_pose_world,
            ObsKey.EE_POSE_BASE: np.concatenate([base_from_ee[:3, 3], matrix_to_quat(base_from_ee[:3, :3])]),
            ObsKey.GRIPPER_OPENING: float(np.clip(measured.gripper, 0.0, 1.0)),
            ObsKey.BASE_POSE: base_pose_world,
            ObsKey.Q: q,
            ObsKey.STEP: int(step),
        }
        obs[ObsKey.RGB], obs[ObsKey.DEPTH], obs[ObsKey.INTRINSICS], obs[ObsKey.WORLD_FROM_CAMERA] = {}, {}, {}, {}
        for name in self.config.cameras:
            self._add_camera(obs, name, frames_by_name[name], world_from_base)
        cloud_frames = [frames_by_name[name] for name in self.config.point_cloud_cameras]
        points, colours = fuse_point_cloud(cloud_frames, self.config.crop_box_arm_mount, world_from_base)
        if len(points) == 0:  # nothing in the crop box: zeros, as the simulator gives
            obs[ObsKey.POINT_CLOUD] = np.zeros((self.config.num_points, 6), np.float32)
        else:
            obs[ObsKey.POINT_CLOUD] = sample_point_cloud(points, colours, self.config.num_points)
        return TimedObservation(obs, stamp, ages)

    def _add_camera(self, obs: Observation, name: str, frame: CameraFrame, world_from_base: np.ndarray) -> None:
        rgb, depth, intrinsics = resize_frame(frame, self.config.image_hw)
        height, width = self.config.image_hw
        if frame.base_from_camera is not None:
            world_from_camera = world_from_base @ frame.base_from_camera
        elif name in self.kinematics.camera_names:
            world_from_camera = self.kinematics.world_from_camera(name)
        else:
            raise CameraError(f"camera {name!r} has no base_from_camera calibration and is not on the robot model")
        if intrinsics is None:
            if name != "wrist":
                raise CameraError(f"camera {name!r} has no intrinsics")
            intrinsics = intrinsics_from_fovy(WRIST_CAMERA_FOVY_DEG, height, width)
        obs[ObsKey.RGB][name] = rgb
        obs[ObsKey.DEPTH][name] = depth if depth is not None else np.zeros((height, width), np.float32)
        obs[ObsKey.INTRINSICS][name] = intrinsics
        obs[ObsKey.WORLD_FROM_CAMERA][name] = world_from_camera
