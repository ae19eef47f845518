"""TidyBot++'s phone-to-robot mapping: relative motion from touch-down, arm and base targets, two devices.

Axes (``robot_pose_from_webxr``, TidyBot++'s ``convert_webxr_pose``): WebXR has +x right, +y up,
+z back, the robot +x forward, +y left, +z up, so ``p_robot = (-z, -x, y)`` and the quaternion's
vector part likewise; the position then moves from the phone's camera to its centre,
``p += R(q) @ camera_offset_m``, so that turning the phone turns about its middle.

Relative motion: at touch-down (a device's third consecutive pose message; the first two are
skipped because WebXR's pose lags the touch event) the phone pose ``(p0, q0)`` and the robot's
targets are stored; later poses ``(p, q)`` move them by ``dp = p - p0`` and ``dq = q q0^-1``:

- arm mode: ``ee_target_world = (p_ref + dp, dq q_ref)``, a pose in the world, so it stays put
  while the base moves; its base-frame form ``base_from_world @ ee_target_world``
  (:meth:`PhoneMapping.ee_target_base`) is what TidyBot++ compensates when the base turns. The
  gripper is ``clip(g_ref + gripper_delta, 0, 1)``;
- base mode: ``base_target = (x_ref + dp_x, y_ref + dp_y, theta_ref + yaw(dq))``, ``yaw`` the
  heading of ``dq`` applied to +x; the arm's target rides along, fixed in the base frame, unless
  a device drives the arm at the same time.

Devices: the first enabled device is the primary (arm or base); a second one while the primary
is down is the secondary and may drive only the base. A device lifting its finger (an idle
message) gives its role up; :meth:`PhoneMapping.release` lifts every finger (silence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from homer.clients.teleop.messages import IdleMessage, PoseMessage
from homer_client.geometry import (
    invert_transform,
    matrix_to_quat,
    planar_pose_to_matrix,
    pose_to_matrix,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)

DEVICE_CAMERA_OFFSET_M = np.array([0.0, 0.02, -0.04])
"""Phone centre relative to its camera, robot axes in the phone's frame (TidyBot++'s, an iPhone 14 Pro)."""
SKIPPED_ENABLED_MESSAGES = 2


def robot_pose_from_webxr(
    position_xr: np.ndarray, quat_xr_wxyz: np.ndarray, camera_offset_m: np.ndarray = DEVICE_CAMERA_OFFSET_M
) -> tuple[np.ndarray, np.ndarray]:
    """WebXR pose (+x right, +y up, +z back) -> (position (3,), quaternion w x y z) in robot axes
    (+x forward, +y left, +z up), moved from the phone's camera to its centre."""
    x, y, z = np.asarray(position_xr, dtype=np.float64)
    qw, qx, qy, qz = np.asarray(quat_xr_wxyz, dtype=np.float64)
    quat = quat_normalize([qw, -qz, -qx, qy])
    return np.array([-z, -x, y]) + quat_to_matrix(quat) @ camera_offset_m, quat


def heading_change(dq_wxyz: np.ndarray) -> float:
    """Yaw (rad) of the rotation ``dq``'s image of +x, TidyBot++'s base heading from the phone."""
    forward = quat_to_matrix(dq_wxyz)[:, 0]
    return math.atan2(forward[1], forward[0])


def _pose7(transform: np.ndarray) -> np.ndarray:
    return np.concatenate([transform[:3, 3], matrix_to_quat(transform[:3, :3])])


@dataclass(frozen=True)
class Targets:
    """What the robot is asked to do now: world end-effector pose (7,), base (x, y, theta), gripper
    (0 open ... 1 closed); ``base_driven`` while a finger drives the base, ``enabled`` while any does."""

    ee_target_world: np.ndarray
    base_target_world: np.ndarray
    gripper: float
    base_driven: bool
    enabled: bool


@dataclass
class _Touch:
    """One finger down on one device: the phone pose and the robot's targets at touch-down."""

    mode: str
    phone_position: np.ndarray
    phone_quat: np.ndarray
    ee_target_world: np.ndarray
    base_target_world: np.ndarray
    gripper: float
    ee_target_base: np.ndarray  # the arm target in the base target's frame, for base mode


class PhoneMapping:
    """TidyBot++'s ``TeleopController``, with targets in the world: feed it every message
    (:meth:`process`) and the measured base each control step (:meth:`observe`)."""

    def __init__(self, camera_offset_m: np.ndarray = DEVICE_CAMERA_OFFSET_M) -> None:
        self.camera_offset_m = np.asarray(camera_offset_m, dtype=np.float64)
        self.primary: str | None = None
        self.secondary: str | None = None
        self._enabled_counts: dict[str, int] = {}
        self._touches: dict[str, _Touch] = {}
        self._ee_target_world: np.ndarray | None = None
        self._base_target_world = np.zeros(3)
        self._base_pose_world = np.zeros(3)
        self._gripper = 0.0

    @property
    def initialized(self) -> bool:
        return self._ee_target_world is not None

    def reset(self, ee_pose_world: np.ndarray, base_pose_world: np.ndarray, gripper: float) -> None:
        """Forget every device; targets start at the measured state."""
        self.primary = self.secondary = None
        self._enabled_counts.clear()
        self._touches.clear()
        self._ee_target_world = np.asarray(ee_pose_world, dtype=np.float64).copy()
        self._base_pose_world = np.asarray(base_pose_world, dtype=np.float64).copy()
        self._base_target_world = self._base_pose_world.copy()
        self._gripper = float(np.clip(gripper, 0.0, 1.0))

    def observe(self, base_pose_world: np.ndarray) -> None:
        """The measured base; while no finger is down the base target follows it."""
        self._base_pose_world = np.asarray(base_pose_world, dtype=np.float64).copy()
        if self.primary is None:
            self._base_target_world = self._base_pose_world.copy()

    def release(self) -> None:
        """Every finger lifted: the targets hold, the next touch starts from them."""
        self.primary = self.secondary = None
        self._enabled_counts.clear()
        self._touches.clear()

    def process(self, message: PoseMessage | IdleMessage) -> None:
        """One device message: assign roles, set touch-down references, move the targets."""
        if not self.initialized:
            return
        device = message.device_id
        if isinstance(message, IdleMessage):
            self._enabled_counts[device] = 0
            self._touches.pop(device, None)
            if device == self.primary:
                self.primary = None
            elif device == self.secondary:
                self.secondary = None
            return
        count = self._enabled_counts.get(device, 0) + 1
        self._enabled_counts[device] = count
        if count <= SKIPPED_ENABLED_MESSAGES:
            return
        if self.primary is None and device != self.secondary:
            self.primary = device
        elif self.secondary is None and device != self.primary:
            self.secondary = device
        if device not in (self.primary, self.secondary):
            return  # a third device
        mode = "base" if device == self.secondary else message.teleop_mode
        position, quat = robot_pose_from_webxr(message.position_xr, message.quat_xr_wxyz, self.camera_offset_m)
        touch = self._touches.get(device)
        if touch is None or touch.mode != mode:
            touch = self._touch_down(mode, position, quat)
            self._touches[device] = touch
        dp = position - touch.phone_position
        dq = quat_multiply(quat, quat_conjugate(touch.phone_quat))
        if mode == "arm":
            target = np.concatenate(
                [touch.ee_target_world[:3] + dp, quat_normalize(quat_multiply(dq, touch.ee_target_world[3:]))]
            )
            self._ee_target_world = target
            self._gripper = float(np.clip(touch.gripper + message.gripper_delta, 0.0, 1.0))
            return
        theta_target = touch.base_target_world[2] + heading_change(dq)
        theta_now = self._base_target_world[2]
        theta_now += (theta_target - theta_now + math.pi) % (2.0 * math.pi) - math.pi  # unwrapped
        self._base_target_world = np.array(
            [touch.base_target_world[0] + dp[0], touch.base_target_world[1] + dp[1], theta_now]
        )
        if not self._arm_driven():
            carried = planar_pose_to_matrix(self._base_target_world) @ pose_to_matrix(
                touch.ee_target_base[:3], touch.ee_target_base[3:]
            )
            self._ee_target_world = _pose7(carried)

    def _touch_down(self, mode: str, position: np.ndarray, quat: np.ndarray) -> _Touch:
        assert self._ee_target_world is not None
        base_ref = self._base_pose_world.copy() if mode == "base" else self._base_target_world.copy()
        return _Touch(
            mode=mode,
            phone_position=position,
            phone_quat=quat,
            ee_target_world=self._ee_target_world.copy(),
            base_target_world=base_ref,
            gripper=self._gripper,
            ee_target_base=self.ee_target_base(base_ref),
        )

    def _arm_driven(self) -> bool:
        return any(t.mode == "arm" for t in self._touches.values())

    def ee_target_base(self, base_pose_world: np.ndarray) -> np.ndarray:
        """The arm's target (7,) in the frame of the base at ``base_pose_world``: ``base_from_world @ ee_target_world``."""
        assert self._ee_target_world is not None
        world_from_ee = pose_to_matrix(self._ee_target_world[:3], self._ee_target_world[3:])
        return _pose7(invert_transform(planar_pose_to_matrix(base_pose_world)) @ world_from_ee)

    def targets(self) -> Targets:
        if self._ee_target_world is None:
            raise RuntimeError("PhoneMapping.reset() must run before targets()")
        return Targets(
            ee_target_world=self._ee_target_world.copy(),
            base_target_world=self._base_target_world.copy(),
            gripper=self._gripper,
            base_driven=any(t.mode == "base" for t in self._touches.values()),
            enabled=self.primary is not None,
        )
