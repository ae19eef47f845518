"""Every weight, limit and tolerance of the whole-body controller (the paper's values), in one dataclass.

The controller and the mink reference loop read the same ``WbcConfig``, so they solve one problem.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from homer_wbc.robot_model import ARM_VELOCITY_LIMIT, BASE_VELOCITY_LIMIT, RETRACT_Q

# QP back-ends: daqp and clarabel are called directly; the others go through qpsolvers.
DIRECT_SOLVERS: tuple[str, ...] = ("daqp", "clarabel")
QPSOLVERS_SOLVERS: tuple[str, ...] = ("quadprog", "osqp")
SOLVERS: tuple[str, ...] = DIRECT_SOLVERS + QPSOLVERS_SOLVERS


@dataclass(frozen=True)
class WbcConfig:
    """Tasks, limits and solver settings of one differential-IK problem per control step.

    Tasks (mink semantics; ``e`` is a task error, ``J`` its jacobian, costs weight residuals):

    - frame task on ``pinch_site``: residual ``diag(position_cost, orientation_cost) (J dq + e)``
      with ``e = log(T_site^-1 T_target)`` (body twist), gain 1, plus the Levenberg-Marquardt
      term ``lm_damping * ||cost * e||²`` on the Hessian diagonal;
    - posture task toward ``retract_q``: cost ``posture_cost`` on every arm joint, 0 on the base;
    - damping task: cost ``base_damping_cost`` on the base joints, 0 on the arm;
    - ``qp_damping``: the global damping that ``mink.solve_ik`` adds to every diagonal entry.

    Limits: joint velocity (``base_velocity_limit`` in m/s, m/s, rad/s; ``arm_velocity_limit``
    in rad/s), joint position (mink ``ConfigurationLimit`` with ``configuration_limit_gain``)
    and, when ``collision_avoidance`` is on, a minimum distance between the arm/gripper geoms
    and the base/camera-mount geoms (mink ``CollisionAvoidanceLimit``).

    Iteration: up to ``max_iterations`` QP solves per control step of ``dt`` seconds, each one
    integrating over ``dt / max_iterations``; stop once the frame error's translation and
    rotation parts are below ``position_tolerance_m`` and ``orientation_tolerance_rad``.

    ``clarabel_tolerance``: Clarabel's ``tol_gap_abs``, ``tol_gap_rel``, ``tol_feas`` and
    ``tol_ktratio``. An interior-point solution is accurate to about tolerance / curvature, and
    along the joint directions the frame task leaves free only the posture cost curves the
    objective (``posture_cost² = 4e-6``): Clarabel's default 1e-8 leaves joint errors of
    ~3e-3 rad there, 1e-13 about 1e-6 rad (1e-14 makes Clarabel give up on some steps).

    ``arm_collision_geoms`` / ``base_collision_geoms``: geom names; ``None`` selects them from
    the model (see ``homer_wbc.limits.collision_geom_groups``).
    """

    dt: float = 0.1
    max_iterations: int = 20
    position_cost: float = 1.0
    orientation_cost: float = 1.0
    lm_damping: float = 1.0
    posture_cost: float = 2e-3
    base_damping_cost: float = 1.5
    qp_damping: float = 1e-12
    position_tolerance_m: float = 1e-4
    orientation_tolerance_rad: float = 1e-4
    configuration_limit_gain: float = 0.95
    base_velocity_limit: tuple[float, float, float] = tuple(float(v) for v in BASE_VELOCITY_LIMIT)  # type: ignore[assignment]
    arm_velocity_limit: tuple[float, ...] = tuple(float(v) for v in ARM_VELOCITY_LIMIT)
    retract_q: tuple[float, ...] = tuple(float(v) for v in RETRACT_Q)
    solver: str = "daqp"
    clarabel_tolerance: float = 1e-13
    daqp_primal_tolerance: float = 1e-10
    collision_avoidance: bool = False
    collision_min_distance_m: float = 0.02
    collision_detection_distance_m: float = 0.10
    collision_gain: float = 0.85
    arm_collision_geoms: tuple[str, ...] | None = None
    base_collision_geoms: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        positive = {"dt": self.dt, "collision_detection_distance_m": self.collision_detection_distance_m}
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"WbcConfig.{name} must be a positive number, got {value!r}")
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ValueError(f"WbcConfig.max_iterations must be an integer >= 1, got {self.max_iterations!r}")
        non_negative = {
            "position_cost": self.position_cost,
            "orientation_cost": self.orientation_cost,
            "lm_damping": self.lm_damping,
            "posture_cost": self.posture_cost,
            "base_damping_cost": self.base_damping_cost,
            "qp_damping": self.qp_damping,
            "position_tolerance_m": self.position_tolerance_m,
            "orientation_tolerance_rad": self.orientation_tolerance_rad,
            "collision_min_distance_m": self.collision_min_distance_m,
        }
        if not (math.isfinite(self.clarabel_tolerance) and self.clarabel_tolerance > 0.0):
            raise ValueError(f"WbcConfig.clarabel_tolerance must be a positive number, got {self.clarabel_tolerance!r}")
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"WbcConfig.{name} must be a finite number >= 0, got {value!r}")
        for name, gain in (
            ("configuration_limit_gain", self.configuration_limit_gain),
            ("collision_gain", self.collision_gain),
        ):
            if not 0.0 < gain <= 1.0:
                raise ValueError(f"WbcConfig.{name} must be in (0, 1], got {gain!r}")
        if self.collision_min_distance_m >= self.collision_detection_distance_m:
            raise ValueError(
                "WbcConfig.collision_min_distance_m must be below collision_detection_distance_m, got "
                f"{self.collision_min_distance_m} >= {self.collision_detection_distance_m}"
            )
        if len(self.base_velocity_limit) != 3 or len(self.arm_velocity_limit) != 7:
            raise ValueError("WbcConfig velocity limits need 3 base values and 7 arm values")
        if not all(math.isfinite(v) and v > 0 for v in (*self.base_velocity_limit, *self.arm_velocity_limit)):
            raise ValueError("WbcConfig velocity limits must be positive and finite")
        if len(self.retract_q) != 10 or not all(math.isfinite(v) for v in self.retract_q):
            raise ValueError(f"WbcConfig.retract_q needs 10 finite values, got {self.retract_q!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"WbcConfig.solver must be one of {SOLVERS}, got {self.solver!r}")

    def solver_settings(self) -> dict[str, float]:
        """Keyword settings of ``solver`` (as ``qpsolvers`` / ``mink.solve_ik`` take them)."""
        if self.solver == "clarabel":
            tolerance = self.clarabel_tolerance
            return {"tol_gap_abs": tolerance, "tol_gap_rel": tolerance, "tol_feas": tolerance, "tol_ktratio": tolerance}
        if self.solver == "daqp":
            return {"primal_tol": self.daqp_primal_tolerance}
        return {}

    @property
    def substep_dt(self) -> float:
        """Integration time of one QP solve: ``dt / max_iterations`` seconds."""
        return self.dt / self.max_iterations
