"""``homer.v1.WholeBodyController`` over ``homer_wbc.controller.WholeBodyController``.

Stateless: each ``Solve`` is one differential-IK step from the request's ``q`` toward the target
pose (world frame, ``ee_site``). A controller keeps solver state and is not thread-safe, so each
handler thread builds its own on a private copy of the ``MjModel``; requests run in parallel
without a lock.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections.abc import Callable

import grpc
import mujoco
import numpy as np
from homer.services.server import translate_errors
from homer_client import wire
from homer_client.v1 import wbc_pb2, wbc_pb2_grpc

from homer_wbc.config import WbcConfig
from homer_wbc.controller import WholeBodyController

SERVICE_NAME = wbc_pb2.DESCRIPTOR.services_by_name["WholeBodyController"].full_name
DEFAULT_MAX_TARGET_DISTANCE_M = 3.0


def controller_factory(model: mujoco.MjModel, config: WbcConfig | None = None) -> Callable[[], WholeBodyController]:
    """A function that builds a fresh controller on a private copy of ``model``."""

    def build() -> WholeBodyController:
        return WholeBodyController(copy.copy(model), config)

    return build


class WholeBodyControllerServicer(wbc_pb2_grpc.WholeBodyControllerServicer):
    """Serves ``Solve`` and ``GetInfo`` with one controller per handler thread.

    One more controller, built here, answers ``GetInfo`` and proves the model works before the
    server reports SERVING. ``Solve`` refuses (``ValueError``): a ``q`` without one finite value per
    joint or more than one control step (``velocity_limit * dt``) beyond a limit, so that
    ``q_command`` stays inside the limits ``GetInfo`` reports (farther out is a caller's bug, such
    as degrees); an unset ``control_mode``; a target over ``max_target_distance_m`` from the base
    origin ``(q[0], q[1], 0)`` (a wrong frame or unit, not a reachable goal).
    """

    def __init__(
        self,
        make_controller: Callable[[], WholeBodyController],
        max_target_distance_m: float = DEFAULT_MAX_TARGET_DISTANCE_M,
    ) -> None:
        if not (max_target_distance_m > 0 and math.isfinite(max_target_distance_m)):
            raise ValueError(f"max_target_distance_m must be a positive number, got {max_target_distance_m}")
        self._make_controller = make_controller
        self._local = threading.local()
        self.max_target_distance_m = float(max_target_distance_m)
        self.reference = make_controller()  # for GetInfo; never solves
        self.joint_names: tuple[str, ...] = tuple(self.reference.joint_names)
        # q may lie this far beyond a limit and still be brought inside by one command.
        step = np.asarray(self.reference.velocity_limit, np.float64) * float(self.reference.dt)
        self._q_low = np.asarray(self.reference.lower, np.float64) - step
        self._q_high = np.asarray(self.reference.upper, np.float64) + step

    def _controller(self) -> WholeBodyController:
        controller = getattr(self._local, "controller", None)
        if controller is None:
            controller = self._local.controller = self._make_controller()
        return controller

    def _validated_q(self, values: list[float]) -> np.ndarray:
        q = np.asarray(values, dtype=np.float64)
        if q.shape != (len(self.joint_names),):
            raise ValueError(
                f"q: expected {len(self.joint_names)} joint positions ({', '.join(self.joint_names)}), got {q.size}"
            )
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"q[{i}] ({self.joint_names[i]}) must be finite, got {q[i]}")
        outside = np.flatnonzero((q < self._q_low) | (q > self._q_high))
        if outside.size:
            i = int(outside[0])
            reference = self.reference
            raise ValueError(
                f"q[{i}] ({self.joint_names[i]}) = {q[i]:.6g} is outside its limits "
                f"[{reference.lower[i]:.4g}, {reference.upper[i]:.4g}] by more than one control step "
                f"({reference.velocity_limit[i] * reference.dt:.3g} at {reference.velocity_limit[i]:.3g}/s over "
                f"{reference.dt:g} s; {outside.size} joint(s) outside)"
            )
        return q

    def check_target_distance(self, position: np.ndarray, q: np.ndarray) -> None:
        """``ValueError`` when ``position`` (world) is over ``max_target_distance_m`` from the base at ``q``."""
        base_origin = np.array([q[0], q[1], 0.0])
        distance_m = float(np.linalg.norm(position - base_origin))
        if distance_m > self.max_target_distance_m:
            raise ValueError(
                f"target: position {np.round(position, 3).tolist()} is {distance_m:.2f} m from the base at "
                f"{np.round(base_origin, 3).tolist()}; the limit is {self.max_target_distance_m:g} m "
                f"(server flag --max-target-distance-m)"
            )

    @translate_errors
    def Solve(self, request: wbc_pb2.SolveRequest, context: grpc.ServicerContext) -> wbc_pb2.SolveResponse:
        q = self._validated_q(list(request.q))
        if not request.HasField("target"):
            raise ValueError("target: missing (the desired end-effector pose in the world frame)")
        # Checked here, normalised by the controller itself: the same arithmetic as in-process.
        position, quaternion = wire.pose_from_proto(request.target, "target", normalize=False)
        mode = wire.control_mode_from_proto(request.control_mode, "control_mode")
        self.check_target_distance(position, q)
        controller = self._controller()
        start = time.perf_counter()
        result = controller.solve(q, (position, quaternion), mode=mode)
        solve_time_ms = (time.perf_counter() - start) * 1e3
        return wbc_pb2.SolveResponse(
            q_command=np.asarray(result.q_command, dtype=np.float64).tolist(),
            converged=bool(result.converged),
            position_error_m=float(result.position_error_m),
            orientation_error_rad=float(result.orientation_error_rad),
            iterations=int(result.iterations),
            solve_time_ms=solve_time_ms,
        )

    @translate_errors
    def GetInfo(self, request: wbc_pb2.GetInfoRequest, context: grpc.ServicerContext) -> wbc_pb2.RobotInfo:
        reference = self.reference
        return wbc_pb2.RobotInfo(
            joint_names=list(self.joint_names),
            lower=np.asarray(reference.lower, dtype=np.float64).tolist(),
            upper=np.asarray(reference.upper, dtype=np.float64).tolist(),
            retract_q=np.asarray(reference.retract_q, dtype=np.float64).tolist(),
            ee_site=reference.ee_site,
            velocity_limit=np.asarray(reference.velocity_limit, dtype=np.float64).tolist(),
            dt=float(reference.dt),
        )


def add_to_server(servicer: WholeBodyControllerServicer) -> tuple[Callable, WholeBodyControllerServicer]:
    """The ``(add_fn, servicer)`` pair ``homer.services.server.build_server`` takes."""
    return (wbc_pb2_grpc.add_WholeBodyControllerServicer_to_server, servicer)
