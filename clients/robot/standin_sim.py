"""The stand-in robot's physics: the project's MuJoCo TidyBot++ stepped in real time, driven as the real controllers drive it.

The base follows its pose target in the odometry frame (zeroed by a base reset) within
per-axis velocity and acceleration limits (tidybot2's Vehicle); the arm moves its joint command
toward the target within ``ARM_MAX_VEL_RAD_S``, each target unwrapped to the 2 pi-equivalent
nearest the measured joints (HoMeR's JointCompliantController); the gripper actuator takes
``gripper_pos``. Both hold still when no command came for ``COMMAND_TIMEOUT_S``, as on the robot.
With ``marker``, the gripper carries ``homer calibrate``'s ArUco marker (:func:`add_marker_plate`).
"""

from __future__ import annotations

import threading
import time

import mujoco
import numpy as np
from homer.clients.sim.tasks import make_task

from homer_robot import frames, tidybot
from homer_wbc.robot_model import (
    ARM_RETRACT_Q,
    EE_SITE,
    GRIPPER_ACTUATOR,
    PINCH_OFFSET_M,
    RETRACT_Q,
    TIDYBOT_ARM_MOUNT,
    build_robot_spec,
    controlled_actuator_indices,
    controlled_qpos_indices,
    gripper_opening,
)

RETRACT_TOLERANCE_RAD = 0.005
RETRACT_TIMEOUT_S = 15.0
MARKER_TEXTURE_PX = 240  # the printed square; a white border of a quarter of it on each side
MARKER_BORDER_PX = 60
GRIPPER_FROM_MARKER = np.array([[-1.0, 0, 0, 0], [0, 1, 0, 0.1], [0, 0, -1, 0], [0, 0, 0, 1]])
"""Where the stand-in's ``--marker`` plate holds the marker, in the gripper frame (the pinch site: z along
the approach, x across the fingers): 0.1 m beside the pinch point along +y, facing back along -z, its up
along +y. ``homer calibrate``'s default poses show a marker there to both base cameras; the solve
estimates the real offset."""


def add_marker_plate(spec: mujoco.MjSpec, marker_length_m: float = 0.05) -> None:
    """ArUco marker 0 (DICT_4X4_50, ``marker_length_m`` black square in a white border) on a thin plate fixed
    to the gripper's ``tool`` body at ``GRIPPER_FROM_MARKER`` (the marker frame of ``homer_robot.calibration``:
    the plate's +z face shows the marker); no collision and 1 g of mass."""
    import cv2  # the robot extra: every `homer` command imports this module (camera_specs)

    from homer_robot.calibration import MARKER_DICTIONARY, MARKER_ID

    marker = cv2.aruco.generateImageMarker(
        cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), MARKER_ID, MARKER_TEXTURE_PX
    )
    image = np.repeat(np.pad(marker, MARKER_BORDER_PX, constant_values=255)[:, :, None], 3, axis=2)
    texture = spec.add_texture(name="calibration_marker", type=mujoco.mjtTexture.mjTEXTURE_2D)
    texture.width, texture.height, texture.nchannel = image.shape[1], image.shape[0], 3
    texture.data = image.tobytes()
    material = spec.add_material(name="calibration_marker", specular=0.0, shininess=0.0)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "calibration_marker"
    half_m = 0.5 * marker_length_m * (MARKER_TEXTURE_PX + 2 * MARKER_BORDER_PX) / MARKER_TEXTURE_PX
    tool_from_marker = GRIPPER_FROM_MARKER.copy()
    tool_from_marker[2, 3] += PINCH_OFFSET_M  # the gripper frame is the pinch site, PINCH_OFFSET_M along tool z
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, tool_from_marker[:3, :3].reshape(-1))
    spec.body("tool").add_geom(
        name="calibration_marker",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[half_m, half_m, 0.001],
        pos=tool_from_marker[:3, 3] - 0.001 * tool_from_marker[:3, 2],  # the +z face on the marker frame
        quat=quat,
        material="calibration_marker",
        mass=0.001,
        contype=0,
        conaffinity=0,
    )


class SimRobot:
    """One simulated TidyBot++ in the task's scene, stepped by a background thread at ``control_hz``;
    with ``marker``, holding ``homer calibrate``'s ArUco marker (:func:`add_marker_plate`)."""

    def __init__(self, task: str = "cube", seed: int = 0, control_hz: float = 100.0, marker: bool = False) -> None:
        rng = np.random.default_rng(seed)
        scene = self.task = make_task(task)
        spec = build_robot_spec(floor=True, keyframes=False, arm_mount=TIDYBOT_ARM_MOUNT)  # the real robot's
        if marker:
            add_marker_plate(spec)
        scene.build_scene(spec, rng)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._qpos = controlled_qpos_indices(self.model)
        self._actuators = controlled_actuator_indices(self.model)
        self._gripper_actuator = self.model.actuator(GRIPPER_ACTUATOR).id
        self.data.qpos[self._qpos] = RETRACT_Q
        self.data.ctrl[self._actuators] = RETRACT_Q
        mujoco.mj_forward(self.model, self.data)
        scene.initialize(self.model, self.data, rng)
        mujoco.mj_forward(self.model, self.data)
        self.period_s = 1.0 / control_hz
        self._substeps = max(1, round(self.period_s / self.model.opt.timestep))
        self.lock = threading.RLock()
        self._max_vel = np.array(tidybot.BASE_MAX_VEL)
        self._max_accel = np.array(tidybot.BASE_MAX_ACCEL)
        self._world_from_odom = np.eye(4)
        self._base_cmd_odom = np.zeros(3)
        self._base_vel = np.zeros(3)
        self._base_target_odom = np.zeros(3)
        self._arm_cmd = ARM_RETRACT_Q.copy()
        self._arm_target = ARM_RETRACT_Q.copy()
        self._arm_vel_limit = np.array(tidybot.ARM_MAX_VEL_RAD_S)
        self._arm_retracting = False
        self._gripper = 0.0
        self._last_base_command = self._last_arm_command = -np.inf
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="standin-physics", daemon=True)
        self._thread.start()

    # Commands (called from the RPC servers' threads) ------------------------------------------

    def reset_base(self, max_vel: tuple[float, ...], max_accel: tuple[float, ...]) -> None:
        """A new controller: odometry zeroed at the base's current pose, no motion."""
        with self.lock:
            self._max_vel, self._max_accel = np.array(max_vel, float), np.array(max_accel, float)
            self._world_from_odom = frames.planar_pose_to_matrix(self._base_q_world())
            self._base_cmd_odom = np.zeros(3)
            self._base_target_odom = np.zeros(3)
            self._base_vel = np.zeros(3)
            self._last_base_command = -np.inf

    def set_base_target(self, base_pose_odom: np.ndarray) -> None:
        with self.lock:
            self._base_target_odom = np.asarray(base_pose_odom, float).copy()
            self._last_base_command = time.monotonic()

    def base_pose_odom(self) -> np.ndarray:
        with self.lock:
            return frames.base_pose_odom_from_world(self._base_q_world(), self._world_from_odom)

    def reset_arm(self) -> None:
        """Open the gripper and move to the retract pose (blocking, as the Kinova's open_gripper and retract are)."""
        with self.lock:
            self._gripper = 0.0
            self._arm_target = self._unwrap_near_measured(ARM_RETRACT_Q)
            self._arm_retracting = True
        deadline = time.monotonic() + RETRACT_TIMEOUT_S
        while time.monotonic() < deadline:
            with self.lock:
                opened = gripper_opening(self.model, self.data) < 0.02
                if opened and np.max(np.abs(self._arm_q() - self._arm_target)) < RETRACT_TOLERANCE_RAD:
                    self._arm_retracting = False
                    self._last_arm_command = -np.inf
                    return
            time.sleep(self.period_s)
        raise RuntimeError(f"stand-in arm did not reach the retract pose within {RETRACT_TIMEOUT_S} s")

    def set_arm_target(self, arm_qpos: np.ndarray, gripper_pos: float) -> None:
        with self.lock:
            self._arm_target = self._unwrap_near_measured(np.asarray(arm_qpos, float))
            self._gripper = float(np.clip(gripper_pos, 0.0, 1.0))
            self._last_arm_command = time.monotonic()

    def arm_q(self) -> np.ndarray:
        with self.lock:
            return self._arm_q()

    def arm_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The pinch point's position and (w, x, y, z) orientation in the arm's base frame, and the gripper.

        The arm's base frame is the model's ``arm_base`` body (at the base centre, 0.335 m up; the
        real mount is 0.1199 m ahead and 0.3948 m up). The pinch point is the flange + 0.12 m, as
        the Kinova URDF's ``tool_frame`` that tidybot2's ``get_tool_pose`` reports.
        """
        with self.lock:
            mount = self.data.body("arm_base")
            site = self.data.site(EE_SITE)
            mount_rot = mount.xmat.reshape(3, 3)
            position = mount_rot.T @ (site.xpos - mount.xpos)
            rotation = mount_rot.T @ site.xmat.reshape(3, 3)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, rotation.reshape(-1))
            return position, quat, gripper_opening(self.model, self.data)

    def task_success(self) -> bool:
        """Whether the task's success test (the simulator's, ``Task.success``) holds in the current state."""
        with self.lock:
            return bool(self.task.success(self.model, self.data))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    # Physics thread ---------------------------------------------------------------------------

    def _base_q_world(self) -> np.ndarray:
        return self.data.qpos[self._qpos[:3]].copy()

    def _arm_q(self) -> np.ndarray:
        return self.data.qpos[self._qpos[3:]].copy()

    def _unwrap_near_measured(self, qpos: np.ndarray) -> np.ndarray:
        q = self._arm_q()
        return q + frames.wrap_to_pi(qpos - q)

    def _run(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                self._control(time.monotonic())
                for _ in range(self._substeps):
                    mujoco.mj_step(self.model, self.data)
            next_tick += self.period_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -0.1:  # fell behind (a slow machine): run on from now instead of catching up
                next_tick = time.monotonic()

    def _control(self, now: float) -> None:
        dt = self.period_s
        if now - self._last_base_command > tidybot.COMMAND_TIMEOUT_S:
            self._base_target_odom = self._base_cmd_odom.copy()
            self._base_vel = np.zeros(3)
        error = self._base_target_odom - self._base_cmd_odom
        # Fastest approach that can still stop in time, within the velocity and acceleration limits.
        speed = np.minimum(self._max_vel, np.sqrt(2.0 * self._max_accel * np.abs(error)))
        velocity = np.clip(
            np.sign(error) * speed, self._base_vel - self._max_accel * dt, self._base_vel + self._max_accel * dt
        )
        step = velocity * dt
        overshoot = np.abs(step) > np.abs(error)
        step[overshoot] = error[overshoot]
        self._base_vel = np.where(overshoot, 0.0, velocity)
        self._base_cmd_odom = self._base_cmd_odom + step
        base_world = frames.base_pose_world_from_odom(self._base_cmd_odom, self._world_from_odom)

        if now - self._last_arm_command > tidybot.COMMAND_TIMEOUT_S and not self._arm_retracting:
            self._arm_target = self._arm_cmd.copy()
        bound = self._arm_vel_limit * dt
        self._arm_cmd = self._arm_cmd + np.clip(self._arm_target - self._arm_cmd, -bound, bound)
        self.data.ctrl[self._actuators] = np.concatenate([base_world, self._arm_cmd])
        self.data.ctrl[self._gripper_actuator] = self._gripper
