"""``homer calibrate``'s robot: tidybot2's arm server and the cameras of a ``--cameras`` spec.

The arm is a proxy of tidybot2's ``Arm`` (``homer_robot.tidybot.connect_arm``, the authkey from
``HOMER_RPC_AUTHKEY``); each camera (``clients/robot/camera_specs.py``) is read through
:class:`CalibrationCamera`, which gives ``calibrate``'s ``read() -> (rgb, depth_m, intrinsics)``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from homer.clients.robot.camera_specs import open_cameras, parse_camera_specs

from homer_robot import tidybot
from homer_robot.cameras.base import Camera, CameraError

FRESH_FRAME_TIMEOUT_S = 5.0


def parse_address(text: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` -> ``(host, port)``; ``ValueError`` naming ``flag`` otherwise."""
    host, _, port = text.strip().rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{flag} {text!r}: expected HOST:PORT (e.g. localhost:50001)")
    return host, int(port)


class CalibrationCamera:
    """One base camera read as ``calibrate`` reads it: a frame captured after the call, with intrinsics and
    depth (the fused cloud and the ICP use it)."""

    def __init__(self, camera: Camera, timeout_s: float = FRESH_FRAME_TIMEOUT_S) -> None:
        self.camera, self.timeout_s = camera, timeout_s

    def read(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """``(rgb (H, W, 3) uint8, depth_m (H, W) float32 metres or None, intrinsics (3, 3))``, OpenCV axes."""
        requested = time.monotonic()
        frame = self.camera.read(self.timeout_s)
        while frame.timestamp_s < requested:  # the arm has just stopped: a frame from before is stale
            if time.monotonic() - requested > self.timeout_s:
                raise CameraError(f"camera {self.camera.name!r} gave no new frame within {self.timeout_s} s")
            time.sleep(0.01)
            frame = self.camera.read(self.timeout_s)
        if frame.intrinsics is None:
            raise CameraError(f"camera {self.camera.name!r} gives no intrinsics: calibration needs them")
        if frame.depth_m is None:
            raise CameraError(f"camera {self.camera.name!r} gives no depth: a base camera's calibration needs it")
        return frame.rgb, frame.depth_m, frame.intrinsics

    def close(self) -> None:
        self.camera.close()


@dataclass
class CalibrationRobot:
    """The connected arm proxy and cameras by name; ``close()`` closes the cameras."""

    arm: tidybot.ArmProxy
    cameras: dict[str, CalibrationCamera]

    def close(self) -> None:
        for camera in self.cameras.values():
            camera.close()


def connect_robot(arm_server: str, cameras: str) -> CalibrationRobot:
    """The arm at ``arm_server`` (``HOST:PORT``) and the cameras of the spec ``cameras``
    (``NAME=KIND:ARG,...``); raises ``ValueError``, ``RuntimeError``, ``OSError`` (``ConnectionError``,
    ``TimeoutError``) or ``CameraError`` saying what failed, with nothing left open."""
    if not cameras.strip():
        raise ValueError(
            "no cameras: give --cameras NAME=KIND:ARG[,...], e.g. base1=realsense:SERIAL1,base2=realsense:SERIAL2 "
            "on the robot or base1=standin:50002,base2=standin:50002 on the stand-in"
        )
    specs = parse_camera_specs(cameras)
    address = parse_address(arm_server, "--arm-server")
    arm = tidybot.connect_arm(address, tidybot.authkey_from_env())
    opened = open_cameras(specs)
    return CalibrationRobot(arm, {name: CalibrationCamera(camera) for name, camera in opened.items()})
