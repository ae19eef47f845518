"""The WBC service driving TidyBot++ (``homer wbc serve --robot tidybot``): ``StartEpisode``, ``Track``, ``Stop``.

Each ``Track`` solves one control step toward the target from the robot's measured state, clips it to
the joint and velocity limits and sends it to tidybot2's base and arm servers (``homer_robot.tidybot``,
on this computer's loopback; only gRPC faces the network). A watchdog holds the robot (targets = the
measured state) after 2.5 control periods without a ``Track``; a base or arm server error holds it too.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import grpc
import numpy as np
from homer.services.server import status_details, translate_errors
from homer.services.wbc.server import WholeBodyControllerServicer
from homer_client import wire
from homer_client.channel import is_loopback
from homer_client.v1 import wbc_pb2
from homer_client.vocabulary import ControlMode

from homer.config_cli import option
from homer_robot import frames, tidybot
from homer_wbc.controller import WholeBodyController
from homer_wbc.interpolation import base_step_toward
from homer_wbc.robot_model import BASE_JOINTS

_LOGGER = logging.getLogger(__name__)
HOLD_AFTER_PERIODS = 2.5  # the watchdog holds the robot after this many control periods without a Track
HOLD_RETRY_S = 1.0  # how soon the watchdog tries again after a hold failed
_N_BASE = len(BASE_JOINTS)


@dataclass(frozen=True)
class RobotConfig:
    """robot"""

    robot: Literal["sim", "tidybot"] = "sim"
    """'sim': Solve only; 'tidybot': also drive the robot (Track)"""
    base_server: str = field(default="127.0.0.1:50000", metadata=option(metavar="HOST:PORT"))
    """tidybot2's base server on this computer (authkey: $HOMER_RPC_AUTHKEY)"""
    arm_server: str = field(default="127.0.0.1:50001", metadata=option(metavar="HOST:PORT"))
    """tidybot2's arm server on this computer"""
    control_period_s: float = field(default=0.1, metadata=option(metavar="S"))
    """Track period (the solve's dt); no Track for 2.5 periods holds the robot"""


def loopback_address(address: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` as ``(host, port)``; ``ValueError`` unless it names this computer (the protocol is pickle)."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{flag}: expected HOST:PORT, got {address!r}")
    if not is_loopback(address):
        raise ValueError(f"{flag}: {address!r} is not this computer; tidybot2's servers stay on loopback")
    return host.strip("[]"), int(port)


class RobotLinkError(RuntimeError):
    """A base or arm server call failed: ``code`` UNAVAILABLE when unreachable, else INTERNAL."""

    def __init__(self, server: str, address: tuple[str, int], exc: BaseException) -> None:
        self.code = grpc.StatusCode.UNAVAILABLE if isinstance(exc, OSError | EOFError) else grpc.StatusCode.INTERNAL
        super().__init__(f"{server} server at {address[0]}:{address[1]}: {type(exc).__name__}: {exc}")


class Link:
    """One tidybot2 server: connects on first use and again after a connection failure."""

    def __init__(self, name: str, address: tuple[str, int], connect: Callable[[tuple[str, int]], Any]) -> None:
        self.name, self.address, self._connect = name, address, connect
        self._proxy: Any = None

    def call(self, method: str, *args: Any) -> Any:
        try:
            if self._proxy is None:
                self._proxy = self._connect(self.address)
            return getattr(self._proxy, method)(*args)
        except Exception as exc:
            if isinstance(exc, OSError | EOFError):
                self._proxy = None  # connect again next time
            raise RobotLinkError(self.name, self.address, exc) from exc


@dataclass
class _Measured:
    base_pose_odom: np.ndarray
    arm_q: np.ndarray
    gripper: float

    def to_proto(self) -> wbc_pb2.RobotState:
        return wbc_pb2.RobotState(
            base_pose_odom=self.base_pose_odom.tolist(), arm_q=self.arm_q.tolist(), gripper=self.gripper
        )


class TidybotServicer(WholeBodyControllerServicer):
    """``Solve``/``GetInfo`` as in simulation, plus ``StartEpisode``, ``Track`` and ``Stop`` on the robot.

    One lock serialises every robot call (handlers and the watchdog). States: no episode (``Track``
    refused), running, stopped by ``Stop`` (``Track`` refused until ``StartEpisode``).
    """

    def __init__(
        self,
        make_controller: Callable[[], WholeBodyController],
        base: Link,
        arm: Link,
        control_period_s: float,
        max_target_distance_m: float,
    ) -> None:
        super().__init__(make_controller, max_target_distance_m)
        if not control_period_s > 0:
            raise ValueError(f"control_period_s must be positive, got {control_period_s}")
        self.base, self.arm, self.control_period_s = base, arm, float(control_period_s)
        self._track_controller = make_controller()
        self._lock = threading.Lock()
        self._episode_id: str | None = None
        self._stopped_because: str | None = None
        self._last_command_s = time.monotonic()
        self._holding = True
        self._world_from_odom = np.eye(4)
        self._model_arm_q = np.asarray(self.reference.retract_q[_N_BASE:], np.float64)
        self._gripper_command: float | None = None
        self._closing = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="wbc-robot-watchdog", daemon=True)
        self._watchdog.start()

    # Robot state and commands (call with the lock held) ----------------------------------

    def _measure(self) -> _Measured:
        base_pose = np.asarray(self.base.call("get_state")[tidybot.BASE_POSE], np.float64).reshape(3)
        arm_q = np.asarray(self.arm.call("get_qpos"), np.float64).reshape(7)
        gripper = float(np.asarray(self.arm.call("get_state")[tidybot.GRIPPER_POS]).reshape(-1)[0])
        return _Measured(base_pose, arm_q, gripper)

    def _send(self, base_pose_odom: np.ndarray, arm_qpos: np.ndarray, gripper: float) -> None:
        self.base.call("execute_action", tidybot.base_action(base_pose_odom))
        self.arm.call("execute_action", tidybot.arm_action(arm_qpos, gripper))

    def _hold(self, why: str) -> list[RobotLinkError]:
        """Targets = the measured state, each server on its own (one failing still holds the other);
        the gripper keeps its last command (its measured opening would loosen a grasp)."""
        errors: list[RobotLinkError] = []
        try:
            base_pose = self.base.call("get_state")[tidybot.BASE_POSE]
            self.base.call("execute_action", tidybot.base_action(base_pose))
        except RobotLinkError as exc:
            errors.append(exc)
        try:
            arm_q = np.asarray(self.arm.call("get_qpos"), np.float64).reshape(7)
            gripper = self._gripper_command
            if gripper is None:
                gripper = float(np.asarray(self.arm.call("get_state")[tidybot.GRIPPER_POS]).reshape(-1)[0])
            self.arm.call("execute_action", tidybot.arm_action(frames.model_q_to_arm_command(arm_q), gripper))
        except RobotLinkError as exc:
            errors.append(exc)
        self._holding = not errors
        _LOGGER.warning("holding the robot: %s%s", why, "".join(f"; hold failed: {e}" for e in errors))
        return errors

    def _fail(self, context: grpc.ServicerContext, exc: RobotLinkError, what: str) -> None:
        self._hold(f"{what} failed ({exc})")
        _LOGGER.error("%s: %s", what, exc)
        context.abort(exc.code, status_details(str(exc)))

    def _watch(self) -> None:
        retry_at_s = 0.0  # a hold that failed is tried again once a second, not every period
        while not self._closing.wait(self.control_period_s):
            with self._lock:
                now_s = time.monotonic()
                silent_s = now_s - self._last_command_s
                if self._episode_id is None or self._holding or now_s < retry_at_s:
                    continue
                if silent_s > HOLD_AFTER_PERIODS * self.control_period_s:
                    if self._hold(f"no Track for {silent_s:.2f} s"):
                        retry_at_s = now_s + HOLD_RETRY_S

    def close(self) -> None:
        """Stop the watchdog; hold the robot if an episode is running."""
        self._closing.set()
        self._watchdog.join()
        with self._lock:
            if self._episode_id is not None:
                self._hold("the server is shutting down")

    # Handlers ----------------------------------------------------------------------------

    @translate_errors
    def StartEpisode(
        self, request: wbc_pb2.StartEpisodeRequest, context: grpc.ServicerContext
    ) -> wbc_pb2.StartEpisodeResponse:
        if not request.episode_id:
            raise ValueError("episode_id: missing (every Track of the episode names it)")
        with self._lock:
            try:
                if request.reset:
                    self.base.call("reset")
                    self.arm.call("reset")
                measured = self._measure()
            except RobotLinkError as exc:
                self._fail(context, exc, "StartEpisode")
            self._world_from_odom = frames.world_from_odom_at_episode_start(measured.base_pose_odom)
            self._model_arm_q = np.asarray(self.reference.retract_q[_N_BASE:], np.float64)
            self._episode_id, self._stopped_because = request.episode_id, None
            # Not holding yet: without a Track within 2.5 periods the watchdog holds (the robot
            # may still be moving toward the last episode's target).
            self._gripper_command, self._last_command_s, self._holding = None, time.monotonic(), False
            _LOGGER.info("episode %r started (reset: %s)", request.episode_id, request.reset)
            return wbc_pb2.StartEpisodeResponse(measured=measured.to_proto())

    @translate_errors
    def Stop(self, request: wbc_pb2.StopRequest, context: grpc.ServicerContext) -> wbc_pb2.StopResponse:
        with self._lock:
            self._stopped_because = request.reason or "no reason given"
            self._episode_id = None
            errors = self._hold(f"Stop ({self._stopped_because})")
            if errors:
                context.abort(errors[0].code, status_details("; ".join(map(str, errors))))
            try:
                return wbc_pb2.StopResponse(measured=self._measure().to_proto())
            except RobotLinkError as exc:
                self._fail(context, exc, "Stop")

    @translate_errors
    def Measure(self, request: wbc_pb2.MeasureRequest, context: grpc.ServicerContext) -> wbc_pb2.MeasureResponse:
        with self._lock:
            try:
                return wbc_pb2.MeasureResponse(measured=self._measure().to_proto())
            except RobotLinkError as exc:
                self._fail(context, exc, "Measure")

    @translate_errors
    def Track(self, request: wbc_pb2.TrackRequest, context: grpc.ServicerContext) -> wbc_pb2.TrackResponse:
        if not request.HasField("target"):
            raise ValueError("target: missing (the desired end-effector pose in the world frame)")
        position, quaternion = wire.pose_from_proto(request.target, "target", normalize=False)
        mode = wire.control_mode_from_proto(request.control_mode, "control_mode")
        gripper = float(request.gripper)
        if not 0.0 <= gripper <= 1.0:
            raise ValueError(f"gripper: expected 0 (open) .. 1 (closed), got {gripper}")
        base_target = _base_target(request, mode)
        with self._lock:
            if self._episode_id is None:
                why = (
                    f"the robot was stopped by Stop ({self._stopped_because}); call StartEpisode to start the next"
                    if self._stopped_because is not None
                    else "no episode: call StartEpisode first"
                )
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, why)
            if request.episode_id != self._episode_id:
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    f"episode_id {request.episode_id!r} is not the running episode {self._episode_id!r}",
                )
            try:
                return self._track(position, quaternion, mode, gripper, base_target)
            except RobotLinkError as exc:
                self._fail(context, exc, "Track")
            except ValueError:
                raise  # the request's fault (INVALID_ARGUMENT); the watchdog holds if none follows
            except Exception as exc:
                self._hold(f"Track failed ({type(exc).__name__}: {exc})")
                raise

    def _track(
        self, position: np.ndarray, quaternion: np.ndarray, mode: str, gripper: float, base_target: np.ndarray | None
    ) -> wbc_pb2.TrackResponse:
        measured = self._measure()
        base_pose_world = frames.base_pose_world_from_odom(measured.base_pose_odom, self._world_from_odom)
        arm_model = frames.arm_q_to_model(measured.arm_q, self._model_arm_q)
        q = np.concatenate([base_pose_world, arm_model])
        self.check_target_distance(position, q)
        if base_target is not None:  # decoupled: the base's own step, then the arm alone around it
            base_step = self._track_controller.velocity_limit[:_N_BASE] * self._track_controller.dt
            q[:_N_BASE] = base_step_toward(base_pose_world, base_target, base_step)
        start = time.perf_counter()
        result = self._track_controller.solve(q, (position, quaternion), mode=mode)
        solve_time_ms = (time.perf_counter() - start) * 1e3
        q_command = self.within_limits(np.asarray(result.q_command, np.float64), q)
        base_command = frames.base_pose_odom_from_world(q_command[:_N_BASE], self._world_from_odom)
        # The odometry frame may be rotated from the world: clip the base step there again, per axis.
        base_step = self._track_controller.velocity_limit[:_N_BASE] * self._track_controller.dt
        base_command = np.clip(base_command, measured.base_pose_odom - base_step, measured.base_pose_odom + base_step)
        arm_command = frames.model_q_to_arm_command(q_command[_N_BASE:])
        self._send(base_command, arm_command, gripper)
        self._model_arm_q = q_command[_N_BASE:]
        self._gripper_command, self._last_command_s, self._holding = gripper, time.monotonic(), False
        return wbc_pb2.TrackResponse(
            base_pose_odom_command=base_command.tolist(),
            arm_q_command=arm_command.tolist(),
            gripper_command=gripper,
            measured=measured.to_proto(),
            converged=bool(result.converged),
            position_error_m=float(result.position_error_m),
            orientation_error_rad=float(result.orientation_error_rad),
            solve_time_ms=solve_time_ms,
        )

    def within_limits(self, q_command: np.ndarray, q_measured: np.ndarray) -> np.ndarray:
        """``q_command`` within one control step (velocity limit * dt) of ``q_measured``, then within
        the joint limits (the controller's own last clip, repeated here: the robot's safety)."""
        controller = self._track_controller
        step = controller.velocity_limit * controller.dt
        return np.clip(np.clip(q_command, q_measured - step, q_measured + step), controller.lower, controller.upper)


def _base_target(request: wbc_pb2.TrackRequest, mode: str) -> np.ndarray | None:
    """The request's decoupled base target (world x, y, theta), checked; ``None`` when it has none."""
    if not request.base_target_world:
        return None
    base_target = np.asarray(request.base_target_world, np.float64)
    if base_target.shape != (_N_BASE,) or not np.isfinite(base_target).all():
        raise ValueError(f"base_target_world: expected 3 finite numbers (x, y, theta), got {list(base_target)}")
    if mode != ControlMode.ARM_ONLY.value:
        raise ValueError(
            f"base_target_world: decoupled control solves the arm alone; control_mode must be ARM_ONLY, got {mode}"
        )
    return base_target


def tidybot_servicer(
    make_controller: Callable[[], WholeBodyController], config: RobotConfig, max_target_distance_m: float
) -> TidybotServicer:
    """A :class:`TidybotServicer` on the servers of ``config`` (authkey from ``HOMER_RPC_AUTHKEY``)."""
    base_address = loopback_address(config.base_server, "--base-server")
    arm_address = loopback_address(config.arm_server, "--arm-server")
    authkey = tidybot.authkey_from_env()
    base = Link("base", base_address, lambda address: tidybot.connect_base(address, authkey))
    arm = Link("arm", arm_address, lambda address: tidybot.connect_arm(address, authkey))
    return TidybotServicer(make_controller, base, arm, config.control_period_s, max_target_distance_m)


__all__ = ["HOLD_AFTER_PERIODS", "Link", "RobotConfig", "RobotLinkError", "TidybotServicer", "tidybot_servicer"]
