"""The stand-in robot's cameras: its MuJoCo scene rendered in the stand-in's process, served on loopback.

:class:`StandinCameraServer` renders the robot's cameras (colour, and depth for the base cameras)
in one thread at ``fps`` and serves the newest frames through a ``BaseManager`` (``Cameras``) on
127.0.0.1 only (the protocol is pickle), with the authkey from ``HOMER_RPC_AUTHKEY``.
:class:`StandinCamera` is the laptop's side (``--cameras base1=standin:PORT``), a ``Camera``.
``homer robot standin`` serves it beside the base and arm servers (``--camera-port``, default 50002).
"""

from __future__ import annotations

import threading
import time
from multiprocessing.managers import BaseManager
from typing import Any

import numpy as np
from homer.clients.robot.standin_sim import SimRobot
from homer.clients.sim.cameras import CameraRenderer

from homer_robot import tidybot
from homer_robot.cameras.base import CameraError, CameraFrame
from homer_wbc.robot_model import CAMERAS

CAMERAS_TYPE = "Cameras"
DEFAULT_CAMERA_PORT = 50002


class _Views:
    """The newest rendered frame of each camera, as plain dicts of numpy arrays (what the proxy returns)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames: dict[str, dict[str, Any]] = {}
        self.error: str | None = None

    def read(self, name: str) -> dict[str, Any]:
        with self.lock:
            if self.error is not None:
                raise CameraError(f"stand-in cameras stopped: {self.error}")
            if name not in self.frames:
                raise CameraError(f"stand-in camera {name!r} has no frame yet (cameras: {sorted(self.frames)})")
            frame = dict(self.frames[name])
        frame["age_s"] = time.monotonic() - frame.pop("timestamp_s")
        return frame


class _CameraManager(BaseManager):
    """Client side of the camera server."""


_CameraManager.register(CAMERAS_TYPE)


class StandinCameraServer:
    """Renders ``cameras`` of ``robot`` at ``fps`` and serves them on ``127.0.0.1:port`` (0: any free port)."""

    def __init__(
        self,
        robot: SimRobot,
        port: int,
        authkey: bytes,
        cameras: tuple[str, ...] = CAMERAS,
        image_hw: tuple[int, int] = (128, 128),
        fps: float = 15.0,
    ) -> None:
        self.robot, self.cameras, self.image_hw, self.period_s = robot, cameras, image_hw, 1.0 / fps
        self.views = _Views()
        manager = type("StandinCameraManager", (BaseManager,), {})
        manager.register(CAMERAS_TYPE, lambda: self.views)
        self._server = tidybot.stoppable_server(manager(address=(tidybot.DEFAULT_HOST, port), authkey=authkey))
        self.address = tuple(self._server.address)
        self._stop = threading.Event()
        self._render_thread = threading.Thread(target=self._render, name="standin-cameras-render", daemon=True)
        self._serve_thread = threading.Thread(target=self._serve, name="standin-cameras", daemon=True)
        self._render_thread.start()
        self._serve_thread.start()

    def _serve(self) -> None:
        self._server.serve_forever()

    def _render(self) -> None:
        renderer = CameraRenderer(self.robot.model)  # GL context of this thread
        index = 0
        try:
            while not self._stop.is_set():
                start = time.monotonic()
                for camera in self.cameras:
                    with self.robot.lock:
                        frame = renderer.capture(self.robot.data, camera, *self.image_hw, depth=camera != "wrist")
                        body = self.robot.data.body("base_link")
                        world_from_base = np.eye(4)
                        world_from_base[:3, :3] = body.xmat.reshape(3, 3)
                        world_from_base[:3, 3] = body.xpos
                    base_from_camera = None
                    if camera != "wrist":  # the wrist camera rides the arm: the laptop finds it by kinematics
                        base_from_camera = np.linalg.inv(world_from_base) @ frame.world_from_camera
                    with self.views.lock:
                        self.views.frames[camera] = {
                            "rgb": frame.rgb.copy(),
                            "depth_m": None if frame.depth_m is None else frame.depth_m.astype(np.float32),
                            "intrinsics": frame.intrinsics,
                            "base_from_camera": base_from_camera,
                            "frame_index": index,
                            "timestamp_s": time.monotonic(),
                        }
                index += 1
                self._stop.wait(max(0.0, self.period_s - (time.monotonic() - start)))
        except Exception as exc:  # the laptop's next read says why
            with self.views.lock:
                self.views.error = f"{type(exc).__name__}: {exc}"
        finally:
            renderer.close()

    def close(self) -> None:
        self._stop.set()
        self._server.stop()
        self._render_thread.join(timeout=3.0)
        self._serve_thread.join(timeout=3.0)


class StandinCamera:
    """One camera of a :class:`StandinCameraServer`: ``address`` is ``PORT`` or ``127.0.0.1:PORT``."""

    def __init__(self, address: str, name: str, authkey: bytes | None = None) -> None:
        host, _, port = address.rpartition(":")
        if not port.isdigit() or host not in ("", "127.0.0.1", "localhost"):
            raise CameraError(f"standin:{address}: expected PORT or 127.0.0.1:PORT (the server stays on loopback)")
        self.name = name
        manager = _CameraManager(
            address=(host or "127.0.0.1", int(port)), authkey=authkey or tidybot.authkey_from_env()
        )
        try:
            manager.connect()
        except OSError as exc:
            raise CameraError(f"stand-in cameras at {host or '127.0.0.1'}:{port}: {exc}") from None
        self._views = getattr(manager, CAMERAS_TYPE)()

    def read(self, timeout_s: float = 1.0) -> CameraFrame:
        """The newest rendered frame, stamped with its age; waits up to ``timeout_s`` for a first one."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                frame = self._views.read(self.name)
                break
            except CameraError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.02)
        now = time.monotonic()
        return CameraFrame(
            self.name,
            frame["rgb"],
            frame["depth_m"],
            frame["intrinsics"],
            now - float(frame["age_s"]),
            int(frame["frame_index"]),
            frame["base_from_camera"],
        )

    def close(self) -> None:
        """Nothing to release: the proxy's connection closes with it."""
