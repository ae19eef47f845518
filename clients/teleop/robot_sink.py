"""TidyBot++ as the teleoperation sink: targets to ``homer wbc serve --robot tidybot``, observations
from the robot's cameras and its measured state, as ``homer run`` builds them.

Each scene is one WBC episode: ``reset(seed)`` stops the previous one (the robot holds), starts the
next (``StartEpisode``; with ``reset_robot``, arm to retract and gripper open first) and observes.
Every period the session calls ``observe()`` (``Measure`` and the cameras, at the period's start),
then ``step()`` (one ``Track`` toward the targets, see :class:`RobotSink`). The world frame is the
base's pose at ``StartEpisode``. The WBC's watchdog holds the robot when no ``Track`` comes for 2.5
periods (a stalled loop, a closed laptop), whatever this side does.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

from homer.clients.remote import channel_options
from homer.clients.robot.camera_specs import open_cameras, parse_camera_specs
from homer.clients.robot.observe import CROP_BOXES, ObserveConfig, RobotObserver
from homer.clients.teleop.config import CONTROLS, TeleopRobotConfig
from homer.clients.teleop.mapping import Targets
from homer_client.vocabulary import ControlMode, Observation
from homer_client.wbc import WbcClient

from homer_robot.cameras.base import Camera


class RobotSink:
    """Teleoperation targets to the robot through the WBC service; observations from ``cameras``.

    As the simulator's sink: ``whole_body`` control sends the end-effector target alone (the WBC moves
    base and arm together) except while a finger drives the base, when it sends the decoupled form
    (``base_target_world`` with ``arm_only``: the base steps toward its target, the arm is solved
    around it); ``base_arm`` control always sends the decoupled form, so in arm mode the base holds.
    """

    def __init__(
        self, wbc: WbcClient, observer: RobotObserver, task: str, prompt: str, reset_robot: bool, control: str
    ) -> None:
        if control not in CONTROLS:
            raise ValueError(f"control must be one of {list(CONTROLS)}, got {control!r}")
        self.control = control
        self.wbc, self.observer = wbc, observer
        self.task_name, self.prompt, self.reset_robot = task, prompt, reset_robot
        self.success = False  # the robot has no success test: recorded as False
        self._episode_id: str | None = None
        self._step = 0

    @property
    def dataset_layout(self) -> dict[str, Any]:
        """``DatasetWriter``'s cameras, image_size, control_hz, num_points for these observations."""
        config = self.observer.config
        return {
            "cameras": config.cameras,
            "image_size": config.image_hw,
            "control_hz": 10.0,
            "num_points": config.num_points,
        }

    def reset(self, seed: int) -> Observation:
        self._stop("teleop: next scene")
        self._episode_id = f"teleop-{self.task_name}-{seed}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
        measured = self.wbc.start_episode(self._episode_id, reset=self.reset_robot)
        self.observer.start_episode(measured)
        self._step = 0
        return self.observer.observe(measured, 0).obs

    def observe(self) -> Observation:
        """The cameras' newest frames with the state measured now (``StaleFrameError`` if a frame is old)."""
        return self.observer.observe(self.wbc.measure(), self._step).obs

    def step(self, targets: Targets) -> None:
        if self._episode_id is None:
            raise RuntimeError("reset the robot sink before stepping it")
        target = targets.ee_target_world
        if self.control == "base_arm" or targets.base_driven:
            self.wbc.track(
                self._episode_id, target[:3], target[3:], float(targets.gripper), ControlMode.ARM_ONLY,
                base_target_world=targets.base_target_world,
            )  # fmt: skip
        else:
            self.wbc.track(self._episode_id, target[:3], target[3:], float(targets.gripper), ControlMode.WHOLE_BODY)
        self._step += 1

    def _stop(self, reason: str) -> None:
        if self._episode_id is not None:
            self.wbc.stop(reason=reason)
            self._episode_id = None

    def close(self) -> None:
        """Hold the robot (``Stop``), close the cameras and the channel."""
        try:
            self._stop("teleop stopped")
        finally:
            for camera in self.observer.cameras.values():
                camera.close()
            self.wbc.close()


def robot_sink(
    config: TeleopRobotConfig,
    control: str,
    task: str,
    image_size: int,
    num_points: int,
    cameras: Mapping[str, Camera] | None = None,
) -> RobotSink:
    """The sink ``homer teleop --robot tidybot`` drives: the WBC client and the observer of its cameras
    (``cameras``: already open ones instead of ``config.cameras``)."""
    if cameras is None:
        if not config.cameras:
            raise ValueError("--cameras: name the robot's cameras, e.g. base1=realsense:SERIAL1,...,wrist=rtsp:ARM_IP")
        cameras = open_cameras(parse_camera_specs(config.cameras), config.calibration)
    observer = RobotObserver(
        cameras,
        ObserveConfig(
            image_hw=(image_size, image_size), num_points=num_points, crop_box_arm_mount=CROP_BOXES[config.crop]
        ),
    )
    wbc = WbcClient(config.wbc, timeout_s=config.track_timeout_s, **channel_options(config.token, config.tls_ca))
    return RobotSink(wbc, observer, task, config.prompt or task, config.reset_robot, control)
