"""Robot-side client of ``homer.v1.WholeBodyController`` (numpy, grpcio and protobuf only).

    with WbcClient("127.0.0.1:50051") as wbc:
        step = wbc.solve(q, position, quaternion, mode=ControlMode.WHOLE_BODY)
        send_to_robot(step.q_command)
        pending = wbc.solve_ahead(step.q_command, next_position, next_quaternion)  # in flight ...
        step = pending.result()                                                  # ... while the robot moves

``Solve`` is stateless, so a retried solve (``UNAVAILABLE``, until ``retry_deadline_s``) is the same solve.
A server driving the robot (``homer wbc serve --robot tidybot``) also takes ``start_episode``, ``track``
(one attempt, never retried: a late command is a stale one) and ``stop``.
"""

from __future__ import annotations

from dataclasses import dataclass

import grpc
import numpy as np
from numpy.typing import ArrayLike, NDArray

from homer_client import wire
from homer_client.channel import ServiceClient, call_with_retry
from homer_client.v1 import wbc_pb2, wbc_pb2_grpc
from homer_client.vocabulary import ControlMode


@dataclass(frozen=True)
class WbcInfo:
    """The controller's joint order and limits (``RobotInfo``)."""

    joint_names: tuple[str, ...]
    lower: NDArray[np.float64]  # position limits, -inf where unlimited
    upper: NDArray[np.float64]  # +inf where unlimited
    retract_q: NDArray[np.float64]
    ee_site: str
    velocity_limit: NDArray[np.float64]  # rad/s or m/s per joint
    dt: float  # s, the control step the velocity limits are integrated over


@dataclass(frozen=True)
class WbcSolution:
    """One ``Solve`` answer; errors are measured at ``q_command`` by the controller."""

    q_command: NDArray[np.float64]
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    iterations: int
    solve_time_ms: float


@dataclass(frozen=True)
class RobotState:
    """The robot's measured state: base pose in the odometry frame (x m, y m, theta rad), the 7 arm
    joints as the arm reports them ([-pi, pi)) and the gripper (0 open, 1 closed)."""

    base_pose_odom: NDArray[np.float64]
    arm_q: NDArray[np.float64]
    gripper: float


@dataclass(frozen=True)
class TrackResult:
    """One ``Track``: the command sent to the robot and the measured state it was solved from."""

    base_pose_odom_command: NDArray[np.float64]  # (3,) odometry frame
    arm_q_command: NDArray[np.float64]  # (7,) wrapped to [0, 2 pi), as the arm received them
    gripper_command: float
    measured: RobotState
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    solve_time_ms: float


class WbcClient(ServiceClient):
    """A connection to one WBC server; close it (or use ``with``) when done."""

    service = "WBC"
    stub_class = wbc_pb2_grpc.WholeBodyControllerStub
    default_timeout_s = 2.0

    def info(self) -> WbcInfo:
        """The controller's joint names, limits, retract posture, site and control step."""
        reply: wbc_pb2.RobotInfo = self._call(self._stub.GetInfo, wbc_pb2.GetInfoRequest(), "GetInfo")
        return WbcInfo(
            joint_names=tuple(reply.joint_names),
            lower=np.array(reply.lower, dtype=np.float64),
            upper=np.array(reply.upper, dtype=np.float64),
            retract_q=np.array(reply.retract_q, dtype=np.float64),
            ee_site=reply.ee_site,
            velocity_limit=np.array(reply.velocity_limit, dtype=np.float64),
            dt=reply.dt,
        )

    def solve(
        self, q: ArrayLike, position: ArrayLike, quaternion: ArrayLike, mode: ControlMode | str = ControlMode.WHOLE_BODY
    ) -> WbcSolution:
        """Joint command toward the end-effector target (world frame; quaternion w, x, y, z).

        ``q`` is in ``info().joint_names`` order. ``mode``: ``"whole_body"`` or ``"arm_only"``.
        """
        return self._solve_prepared(self._solve_request(q, position, quaternion, mode))

    def solve_ahead(
        self, q: ArrayLike, position: ArrayLike, quaternion: ArrayLike, mode: ControlMode | str = ControlMode.WHOLE_BODY
    ) -> PendingSolve:
        """Send the same ``Solve`` without waiting for it: one attempt, with the deadline
        ``timeout_s``. :meth:`PendingSolve.result` returns its answer, or, if that attempt
        failed in any way, the answer of :meth:`solve` (with its retries) for the same request.
        """
        request = self._solve_request(q, position, quaternion, mode)
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}({self.address!r}) is closed")
        return PendingSolve(self, request, self._stub.Solve.future(request, timeout=self.timeout_s))

    def start_episode(self, episode_id: str, reset: bool = False, timeout_s: float = 60.0) -> RobotState:
        """Start an episode on the robot (``reset``: base odometry to zero, arm to retract, gripper
        open, which takes seconds on the robot: hence its own deadline ``timeout_s``)."""
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}({self.address!r}) is closed")
        request = wbc_pb2.StartEpisodeRequest(episode_id=episode_id, reset=reset)
        reply: wbc_pb2.StartEpisodeResponse = call_with_retry(
            self._stub.StartEpisode,
            request,
            self.service,
            self.address,
            "StartEpisode",
            timeout_s,
            self.retry_deadline_s,
        )
        return _robot_state(reply.measured)

    def track(
        self,
        episode_id: str,
        position: ArrayLike,
        quaternion: ArrayLike,
        gripper: float,
        mode: ControlMode | str = ControlMode.WHOLE_BODY,
        base_target_world: ArrayLike | None = None,
    ) -> TrackResult:
        """Move the robot one control step toward the end-effector target (world frame; w, x, y, z).

        ``base_target_world`` (x, y, theta; with ``mode`` ``arm_only``): decoupled control, the base
        steps toward it and the arm is solved around that step. One attempt with the deadline
        ``timeout_s``: a failure raises ``ServiceError`` at once.
        """
        request = wbc_pb2.TrackRequest(
            episode_id=episode_id,
            target=wire.pose_to_proto(position, quaternion, "target", normalize=False),
            gripper=float(gripper),
            control_mode=wire.control_mode_to_proto(mode),
        )
        if base_target_world is not None:
            request.base_target_world.extend(np.asarray(base_target_world, dtype=np.float64).reshape(-1).tolist())
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}({self.address!r}) is closed")
        reply: wbc_pb2.TrackResponse = call_with_retry(
            self._stub.Track, request, self.service, self.address, "Track", self.timeout_s, 0.0
        )
        return TrackResult(
            base_pose_odom_command=np.array(reply.base_pose_odom_command, dtype=np.float64),
            arm_q_command=np.array(reply.arm_q_command, dtype=np.float64),
            gripper_command=reply.gripper_command,
            measured=_robot_state(reply.measured),
            converged=reply.converged,
            position_error_m=reply.position_error_m,
            orientation_error_rad=reply.orientation_error_rad,
            solve_time_ms=reply.solve_time_ms,
        )

    def measure(self) -> RobotState:
        """The robot's state measured now (one attempt with the deadline ``timeout_s``); commands nothing."""
        if self._closed:
            raise RuntimeError(f"{type(self).__name__}({self.address!r}) is closed")
        reply: wbc_pb2.MeasureResponse = call_with_retry(
            self._stub.Measure, wbc_pb2.MeasureRequest(), self.service, self.address, "Measure", self.timeout_s, 0.0
        )
        return _robot_state(reply.measured)

    def stop(self, reason: str = "") -> RobotState:
        """Hold the robot where it is; ``track`` is refused until the next ``start_episode``."""
        reply: wbc_pb2.StopResponse = self._call(self._stub.Stop, wbc_pb2.StopRequest(reason=reason), "Stop")
        return _robot_state(reply.measured)

    def _solve_prepared(self, request: wbc_pb2.SolveRequest) -> WbcSolution:
        return _solution(self._call(self._stub.Solve, request, "Solve"))

    @staticmethod
    def _solve_request(
        q: ArrayLike, position: ArrayLike, quaternion: ArrayLike, mode: ControlMode | str
    ) -> wbc_pb2.SolveRequest:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 1:
            raise ValueError(f"q: expected a 1-D array of joint positions, got shape {q.shape}")
        return wbc_pb2.SolveRequest(
            q=q.tolist(),
            target=wire.pose_to_proto(position, quaternion, "target", normalize=False),
            control_mode=wire.control_mode_to_proto(mode),
        )


class PendingSolve:
    """A ``Solve`` in flight (:meth:`WbcClient.solve_ahead`)."""

    def __init__(self, client: WbcClient, request: wbc_pb2.SolveRequest, future: grpc.Future) -> None:
        self._client = client
        self.request = request
        self._future = future

    def result(self) -> WbcSolution:
        """The answer; if the call in flight failed, the request again through ``solve``'s retries."""
        try:
            return _solution(self._future.result())
        except grpc.RpcError:
            return self._client._solve_prepared(self.request)

    def cancel(self) -> None:
        """Not needed after all: stop waiting for it (the server may still solve it)."""
        self._future.cancel()


def _solution(reply: wbc_pb2.SolveResponse) -> WbcSolution:
    return WbcSolution(
        q_command=np.array(reply.q_command, dtype=np.float64),
        converged=reply.converged,
        position_error_m=reply.position_error_m,
        orientation_error_rad=reply.orientation_error_rad,
        iterations=reply.iterations,
        solve_time_ms=reply.solve_time_ms,
    )


def _robot_state(state: wbc_pb2.RobotState) -> RobotState:
    return RobotState(
        base_pose_odom=np.array(state.base_pose_odom, dtype=np.float64),
        arm_q=np.array(state.arm_q, dtype=np.float64),
        gripper=state.gripper,
    )
