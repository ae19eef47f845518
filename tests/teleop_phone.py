"""TidyBot++'s phone page, scripted for tests: a Socket.IO client sending its messages at 30 Hz."""

from __future__ import annotations

import time

import socketio

RATE_HZ = 30.0
IDENTITY_XR = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


class Phone:
    """TidyBot++'s page, scripted: a Socket.IO client sending its messages at 30 Hz."""

    def __init__(self, url: str, device_id: str) -> None:
        self.device_id = device_id
        self.echoes: list[float] = []
        self.statuses: list[dict] = []
        self.client = socketio.Client()
        self.client.on("echo", self.echoes.append)
        self.client.on("status", self.statuses.append)
        self.client.connect(url, transports=["websocket"])

    def send(self, data: dict) -> None:
        self.client.send(data)

    def pose(self, mode: str, position_xr, quat_xr=IDENTITY_XR, gripper_delta=0.0, timestamp=None) -> dict:
        x, y, z = position_xr
        data = {
            "timestamp": time.time() * 1000 if timestamp is None else timestamp,
            "device_id": self.device_id,
            "teleop_mode": mode,
            "position": {"x": x, "y": y, "z": z},
            "orientation": quat_xr,
        }
        if mode == "arm":
            data["gripper_delta"] = gripper_delta
        return data

    def stream(
        self, mode: str, duration_s: float, position_at, gripper_at=lambda _: 0.0, quat_at=lambda _: IDENTITY_XR
    ):
        """Hold a finger down for ``duration_s``, the phone at ``position_at(fraction)``, then lift it."""
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < duration_s:
            fraction = elapsed / duration_s
            self.send(self.pose(mode, position_at(fraction), quat_at(fraction), gripper_at(fraction)))
            time.sleep(1.0 / RATE_HZ)
        self.idle()

    def idle(self) -> None:
        self.send({"timestamp": time.time() * 1000, "device_id": self.device_id})

    def state(self, update: str) -> None:
        self.send({"timestamp": time.time() * 1000, "state_update": update})

    def close(self) -> None:
        self.client.disconnect()
