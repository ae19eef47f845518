"""The phone page's Socket.IO ``message`` events, parsed into typed messages (TidyBot++'s protocol).

Three shapes arrive, at the XR frame rate or on a button press:

- a finger is down: ``{timestamp, device_id, teleop_mode: "arm" | "base", position: {x, y, z},
  orientation: {x, y, z, w}, gripper_delta}`` -> :class:`PoseMessage` (``gripper_delta`` only in
  arm mode: the vertical swipe since touch-down, in [-1, 1] of the screen);
- no finger is down: ``{timestamp, device_id}`` -> :class:`IdleMessage`;
- a button: ``{timestamp, state_update: "episode_started" | "episode_ended" | "reset_env"}`` ->
  :class:`StateMessage`.

``timestamp`` is the page's ``Date.now()`` (ms). The pose is WebXR's (+x right, +y up, +z back),
the inverse of the viewer pose's transform as TidyBot++'s page sends it; the quaternion is
converted here from WebXR's x y z w to the project's w x y z. Anything else raises
:class:`MessageError` naming what was wrong.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

TeleopMode = Literal["arm", "base"]
StateUpdate = Literal["episode_started", "episode_ended", "reset_env"]
TELEOP_MODES: tuple[str, ...] = ("arm", "base")
STATE_UPDATES: tuple[str, ...] = ("episode_started", "episode_ended", "reset_env")
MAX_DEVICE_ID_CHARS = 64


class MessageError(ValueError):
    """A message that does not follow the protocol; its text names the offending field."""


@dataclass(frozen=True)
class PoseMessage:
    """A finger is down: the phone's pose in WebXR's axes, and the gripper swipe (0 in base mode)."""

    timestamp_ms: float
    device_id: str
    teleop_mode: TeleopMode
    position_xr: np.ndarray  # (3,) metres, WebXR axes
    quat_xr_wxyz: np.ndarray  # (4,) unit, WebXR axes, w x y z
    gripper_delta: float


@dataclass(frozen=True)
class IdleMessage:
    """No finger is down on ``device_id``."""

    timestamp_ms: float
    device_id: str


@dataclass(frozen=True)
class StateMessage:
    """A button: start or end the recorded episode, or reset the scene."""

    timestamp_ms: float
    state_update: StateUpdate


Message = PoseMessage | IdleMessage | StateMessage


def _number(data: Mapping[str, Any], key: str, where: str) -> float:
    if key not in data:
        raise MessageError(f"{where} has no {key!r}")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MessageError(f"{where}[{key!r}] must be a finite number, got {value!r}")
    return float(value)


def _vector(data: Mapping[str, Any], key: str, axes: str) -> np.ndarray:
    value = data.get(key)
    if not isinstance(value, Mapping):
        raise MessageError(f"message[{key!r}] must be an object with {', '.join(axes)}, got {value!r}")
    return np.array([_number(value, axis, f"message[{key!r}]") for axis in axes])


def parse_message(data: Any) -> Message:
    """One Socket.IO ``message`` payload -> its typed message; raises :class:`MessageError`."""
    if not isinstance(data, Mapping):
        raise MessageError(f"a message must be a JSON object, got {type(data).__name__}")
    timestamp_ms = _number(data, "timestamp", "message")
    if "state_update" in data:
        state = data["state_update"]
        if state not in STATE_UPDATES:
            raise MessageError(f"message['state_update'] must be one of {list(STATE_UPDATES)}, got {state!r}")
        return StateMessage(timestamp_ms, state)
    device_id = data.get("device_id")
    if not isinstance(device_id, str) or not 0 < len(device_id) <= MAX_DEVICE_ID_CHARS:
        raise MessageError(
            f"message['device_id'] must be a string of 1 to {MAX_DEVICE_ID_CHARS} characters, got {device_id!r}"
        )
    if "teleop_mode" not in data:
        return IdleMessage(timestamp_ms, device_id)
    mode = data["teleop_mode"]
    if mode not in TELEOP_MODES:
        raise MessageError(f"message['teleop_mode'] must be one of {list(TELEOP_MODES)}, got {mode!r}")
    position = _vector(data, "position", "xyz")
    x, y, z, w = _vector(data, "orientation", "xyzw")
    quat = np.array([w, x, y, z])
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-3:
        raise MessageError(f"message['orientation'] must be a unit quaternion, got norm {norm:.6g}")
    gripper_delta = 0.0
    if mode == "arm":
        gripper_delta = _number(data, "gripper_delta", "message")
        if not -1.0 <= gripper_delta <= 1.0:
            raise MessageError(f"message['gripper_delta'] must be in [-1, 1], got {gripper_delta!r}")
    return PoseMessage(timestamp_ms, device_id, mode, position, quat / norm, gripper_delta)
