"""An Intel RealSense D435 on the base: colour + depth aligned to colour, 640x480, via pyrealsense2.

Depth is the device's z16 image times its depth scale (metres along the colour camera's optical
axis once aligned); intrinsics come from the colour stream's profile. A reader thread keeps only
the newest frame pair. pyrealsense2 is the optional extra ``realsense`` (``pip install
'homer[realsense]'``), imported when a camera is opened.
"""

from __future__ import annotations

import threading
import time
from types import ModuleType

import numpy as np
from numpy.typing import ArrayLike

from homer_robot.cameras.base import CameraError, CameraFrame, LatestFrame, as_transform

INSTALL_HINT = "pip install 'homer[realsense]' (or pip install pyrealsense2)"


def import_pyrealsense2() -> ModuleType:
    """The pyrealsense2 module, or a ``CameraError`` naming the ``realsense`` extra."""
    try:
        # The optional extra `realsense`: only a robot with RealSense cameras installs it.
        import pyrealsense2
    except ImportError as error:
        raise CameraError(
            f"RealSense cameras need pyrealsense2, which is not installed ({error}); the optional extra "
            f"'realsense' provides it: {INSTALL_HINT}"
        ) from None
    return pyrealsense2


class RealSenseCamera:
    """One RealSense by serial number; ``read()`` gives the newest aligned colour + depth frame."""

    def __init__(
        self,
        serial: str,
        name: str,
        base_from_camera: ArrayLike | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        open_timeout_s: float = 10.0,
    ) -> None:
        rs = import_pyrealsense2()
        self.name, self.serial = name, serial
        self.base_from_camera = None if base_from_camera is None else as_transform(base_from_camera, "base_from_camera")
        self._open_timeout_s = open_timeout_s
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as error:
            raise CameraError(
                f"camera {name!r}: cannot start RealSense {serial} at {width}x{height}@{fps}: {error}"
            ) from None
        device = profile.get_device()
        for sensor in device.query_sensors():
            if sensor.supports(rs.option.frames_queue_size):
                sensor.set_option(rs.option.frames_queue_size, 1)  # no backlog: latency stays low
        self.depth_scale_m = float(device.first_depth_sensor().get_depth_scale())
        colour = rs.video_stream_profile(profile.get_stream(rs.stream.color)).get_intrinsics()
        self.intrinsics = np.array([[colour.fx, 0.0, colour.ppx], [0.0, colour.fy, colour.ppy], [0.0, 0.0, 1.0]])
        self.distortion = np.asarray(colour.coeffs, dtype=np.float64)
        self._align = rs.align(rs.stream.color)
        self._latest = LatestFrame(name)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"camera-{name}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            try:
                frames = self._align.process(self._pipeline.wait_for_frames(1000))
                stamp = time.monotonic()
                colour, depth = frames.get_color_frame(), frames.get_depth_frame()
                if not colour or not depth:
                    continue
                rgb = np.array(colour.get_data(), dtype=np.uint8, copy=True)
                depth_m = np.asarray(depth.get_data(), dtype=np.float32) * np.float32(self.depth_scale_m)
            except RuntimeError as error:  # a timeout or a dropped USB frame: retry, report if it persists
                failures += 1
                if failures >= 5:
                    self._latest.fail(f"RealSense {self.serial}: {error}")
                continue
            failures = 0
            self._latest.publish(
                lambda index, stamp, rgb=rgb, depth_m=depth_m: CameraFrame(
                    self.name, rgb, depth_m, self.intrinsics, stamp, index, self.base_from_camera
                ),
                stamp,
            )

    def read(self, timeout_s: float | None = None) -> CameraFrame:
        """The newest frame; waits at most ``timeout_s`` (default: ``open_timeout_s``) for the first one."""
        return self._latest.get(self._open_timeout_s if timeout_s is None else timeout_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._pipeline.stop()

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
