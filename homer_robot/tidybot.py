"""TidyBot++'s base and arm RPC protocol (tidybot2's ``base_server.py``/``arm_server.py``, HoMeR's arm extension).

Each server is a ``multiprocessing.managers.BaseManager`` serving one registered type on TCP:
``Base`` on port 50000 (``reset, execute_action({'base_pose': (3,)}), get_state() -> {'base_pose'},
close``; the pose is (x, y, theta) in the odometry frame, see ``homer_robot.frames``) and ``Arm``
on 50001 (``reset, execute_action({'arm_qpos': (7,), 'gripper_pos': (1,)}), get_qpos() -> (7,)
in [-pi, pi), get_state() -> {'arm_pos', 'arm_quat', 'gripper_pos'}, close``). The protocol is
pickle-based by TidyBot++'s design, so it stays on the robot computer's loopback with an authkey
from ``HOMER_RPC_AUTHKEY``. Its quaternions are (x, y, z, w) with w >= 0 (pinocchio's ``coeffs``);
:func:`arm_quat_to_wxyz` converts at this boundary, the rest of HoMeR is (w, x, y, z).
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import socket
import threading
import time
from collections.abc import Mapping
from multiprocessing.managers import BaseManager as _MPBaseManager
from multiprocessing.managers import Server
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

AUTHKEY_ENV = "HOMER_RPC_AUTHKEY"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_BASE_PORT = 50000
DEFAULT_ARM_PORT = 50001
CONNECT_TIMEOUT_S = 5.0

BASE_TYPE = "Base"  # the registered type names (BaseManager.register('Base', Base), ...)
ARM_TYPE = "Arm"
BASE_METHODS: tuple[str, ...] = ("reset", "execute_action", "get_state", "close")
ARM_METHODS: tuple[str, ...] = ("reset", "execute_action", "get_qpos", "get_state", "close")

BASE_POSE = "base_pose"  # (3,) x, y (m), theta (rad), odometry frame
ARM_QPOS = "arm_qpos"  # (7,) joint targets, q mod 2 pi (HoMeR's extension)
GRIPPER_POS = "gripper_pos"  # (1,) 0 open ... 1 closed
ARM_POS = "arm_pos"  # (3,) m, the arm's base frame
ARM_QUAT = "arm_quat"  # (4,) x y z w, w >= 0
BASE_STATE_KEYS: tuple[str, ...] = (BASE_POSE,)
ARM_STATE_KEYS: tuple[str, ...] = (ARM_POS, ARM_QUAT, GRIPPER_POS)

# Limits of the robot's own controllers (tidybot2's Vehicle; HoMeR's JointCompliantController).
BASE_MAX_VEL = (0.5, 0.5, 1.57)  # m/s, m/s, rad/s
BASE_MAX_ACCEL = (0.5, 0.5, 1.57)  # what HoMeR's client asks for
BASE_SERVER_DEFAULT_MAX_ACCEL = (0.25, 0.25, 0.79)  # base_server.Base's own default, for a bare Base()
ARM_MAX_VEL_RAD_S = tuple(np.deg2rad([80.0] * 4 + [140.0] * 3))
COMMAND_TIMEOUT_S = 0.25  # both controllers hold still after 2.5 policy periods without a command

FloatArray = NDArray[np.float64]


class BaseManager(_MPBaseManager):
    """Client side of the base server (``BaseManager.register('Base')``)."""


class ArmManager(_MPBaseManager):
    """Client side of the arm server (``ArmManager.register('Arm')``)."""


BaseManager.register(BASE_TYPE)
ArmManager.register(ARM_TYPE)


class BaseProxy(Protocol):
    """What ``BaseManager.Base(...)`` answers: calls run on the server, arguments and results pickled."""

    def reset(self) -> None: ...
    def execute_action(self, action: Mapping[str, np.ndarray]) -> None: ...
    def get_state(self) -> dict[str, np.ndarray]: ...
    def close(self) -> None: ...


class ArmProxy(Protocol):
    """What ``ArmManager.Arm()`` answers."""

    def reset(self) -> None: ...
    def execute_action(self, action: Mapping[str, np.ndarray]) -> None: ...
    def get_qpos(self) -> np.ndarray: ...
    def get_state(self) -> dict[str, np.ndarray]: ...
    def close(self) -> None: ...


class StoppableServer(Server):
    """``multiprocessing``'s manager server whose accepter thread ends once its listener is closed
    (the stock one retries ``accept`` on the closed listener forever, at full speed), so that a
    server run in a thread of a longer-lived process (the stand-in, tests) can be stopped with
    ``server.stop()``. Authentication is unchanged: each
    connection's thread checks the authkey, and a wrong one affects that connection only."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.stop_event = threading.Event()  # set it to stop serving (a client's shutdown request sets it too)

    def serve_forever(self) -> None:
        """Accept connections until ``stop_event`` is set, then return. The stock one also resets the
        process's ``sys.stdout``/``sys.stderr`` and raises ``SystemExit``, which a thread of a longer-lived
        process must not do (it took a test runner's captured streams with it)."""
        accepter = threading.Thread(target=self.accepter, name="manager-accepter", daemon=True)
        accepter.start()
        self.stop_event.wait()
        self._close_listener()
        accepter.join(timeout=2.0)

    def stop(self) -> None:
        """Stop serving: :meth:`serve_forever` returns and the accept loop ends."""
        self.stop_event.set()
        self._close_listener()

    def _close_listener(self) -> None:
        """Close the listening socket, shutting it down first: closing alone does not wake an
        ``accept`` blocked on it in another thread (Linux)."""
        listening = getattr(getattr(self.listener, "_listener", None), "_socket", None)
        if listening is not None:
            with contextlib.suppress(OSError):
                listening.shutdown(socket.SHUT_RDWR)
        self.listener.close()

    def accepter(self) -> None:
        while True:
            try:
                connection = self.listener.accept()
            except OSError:
                if getattr(self.listener, "_listener", None) is None:
                    return  # the listener was closed: the server is stopping
                time.sleep(0.01)  # a failing accept (a reset handshake, no free descriptor) must not spin
                continue
            threading.Thread(target=self.handle_request, args=(connection,), daemon=True).start()


def stoppable_server(manager: _MPBaseManager) -> StoppableServer:
    """The server of an unstarted ``manager`` as a :class:`StoppableServer` (``BaseManager.get_server``
    builds the stock ``Server`` whatever the class's ``_Server`` says)."""
    return StoppableServer(manager._registry, manager._address, manager._authkey, manager._serializer)


def authkey_from_env(environ: Mapping[str, str] | None = None) -> bytes:
    """The shared authkey of both servers, from ``HOMER_RPC_AUTHKEY`` (never a command-line flag)."""
    value = (os.environ if environ is None else environ).get(AUTHKEY_ENV, "")
    if not value:
        raise RuntimeError(
            f"the environment variable {AUTHKEY_ENV} is not set: export the base and arm servers' shared authkey "
            f"(tidybot2's constants.RPC_AUTHKEY) as {AUTHKEY_ENV} before connecting to or starting them"
        )
    return value.encode("utf-8")


def connect_base(
    address: tuple[str, int] = (DEFAULT_HOST, DEFAULT_BASE_PORT),
    authkey: bytes | None = None,
    *,
    max_vel: tuple[float, float, float] = BASE_MAX_VEL,
    max_accel: tuple[float, float, float] = BASE_MAX_ACCEL,
    timeout_s: float = CONNECT_TIMEOUT_S,
) -> BaseProxy:
    """A proxy of a new ``Base`` on the server at ``address``, as HoMeR's client makes it
    (``manager.Base(max_vel=..., max_accel=...)``); ``authkey`` defaults to :func:`authkey_from_env`."""
    return _connect(BaseManager, BASE_TYPE, address, authkey, timeout_s, max_vel=max_vel, max_accel=max_accel)


def connect_arm(
    address: tuple[str, int] = (DEFAULT_HOST, DEFAULT_ARM_PORT),
    authkey: bytes | None = None,
    *,
    timeout_s: float = CONNECT_TIMEOUT_S,
) -> ArmProxy:
    """A proxy of a new ``Arm`` on the server at ``address`` (``manager.Arm()``)."""
    return _connect(ArmManager, ARM_TYPE, address, authkey, timeout_s)


def _connect(
    manager_cls: type[_MPBaseManager],
    type_name: str,
    address: tuple[str, int],
    authkey: bytes | None,
    timeout_s: float,
    **kwargs: Any,
) -> Any:
    """Connect and create the proxy in a helper thread: ``BaseManager.connect`` has no timeout of its own."""
    key = authkey_from_env() if authkey is None else authkey
    where = f"{address[0]}:{address[1]}"
    outcome: dict[str, Any] = {}

    def attempt() -> None:
        try:
            manager = manager_cls(address=tuple(address), authkey=key)
            manager.connect()
            outcome["proxy"] = getattr(manager, type_name)(**kwargs)
        except BaseException as exc:  # handed to the caller's thread below
            outcome["error"] = exc

    thread = threading.Thread(target=attempt, name=f"connect-{type_name}-{where}", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise TimeoutError(f"the tidybot2 {type_name} server at {where} did not answer within {timeout_s} s")
    error = outcome.get("error")
    if isinstance(error, multiprocessing.AuthenticationError):
        raise ConnectionError(
            f"the tidybot2 {type_name} server at {where} refused the authkey: {AUTHKEY_ENV} differs from its key"
        ) from error
    if isinstance(error, OSError | EOFError):
        raise ConnectionError(
            f"could not connect to the tidybot2 {type_name} server at {where} (is it running?): {error}"
        ) from error
    if error is not None:
        raise error
    return outcome["proxy"]


def base_action(base_pose_odom: ArrayLike) -> dict[str, FloatArray]:
    """``{'base_pose': (x, y, theta)}``: a position target in the odometry frame (non-blocking)."""
    return {BASE_POSE: _vector(base_pose_odom, 3, BASE_POSE)}


def arm_action(arm_qpos: ArrayLike, gripper_pos: float) -> dict[str, FloatArray]:
    """``{'arm_qpos': q mod 2 pi (7,), 'gripper_pos': (1,)}`` (see ``frames.model_q_to_arm_command``)."""
    gripper = float(gripper_pos)
    if not 0.0 <= gripper <= 1.0:
        raise ValueError(f"gripper_pos must be in [0, 1] (0 open, 1 closed), got {gripper_pos!r}")
    return {ARM_QPOS: _vector(arm_qpos, 7, ARM_QPOS), GRIPPER_POS: np.array([gripper])}


def arm_quat_to_wxyz(arm_quat: ArrayLike) -> FloatArray:
    """tidybot2's (x, y, z, w) as HoMeR's (w, x, y, z)."""
    x, y, z, w = _vector(arm_quat, 4, ARM_QUAT)
    return np.array([w, x, y, z])


def wxyz_to_arm_quat(quat_wxyz: ArrayLike) -> FloatArray:
    """HoMeR's (w, x, y, z) as tidybot2's (x, y, z, w), w >= 0 as its ``get_state`` enforces."""
    w, x, y, z = _vector(quat_wxyz, 4, "quaternion (w, x, y, z)")
    quat = np.array([x, y, z, w])
    return -quat if w < 0.0 else quat


def _vector(value: ArrayLike, size: int, name: str) -> FloatArray:
    array = np.asarray(value, dtype=np.float64).reshape(-1)
    if array.shape != (size,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be {size} finite numbers, got {value!r}")
    return array
