"""The whole-body controller: one differential-IK control step, mink's QP assembled directly.

Per QP solve, with ``dq`` the displacement of the controlled joints over one sub-step:

    minimize   ||W_f (J_e dq + e)||² + sum_arm (c_p (q + dq - q_retract))²
               + sum_base (c_d dq)² + (qp_damping + lm_damping ||W_f e||²) ||dq||²
    subject to the velocity, position and (optional) collision limits of ``homer_wbc.limits``

with ``e``, ``J_e`` mink's frame-task error and jacobian of ``pinch_site`` toward a world-frame
target (``homer_wbc.frame_error``) and ``W_f = diag(position_cost, orientation_cost)``: the QP
``mink.solve_ik`` builds from a ``FrameTask``, ``PostureTask`` and ``DampingTask``
(``homer_wbc.reference`` runs it through mink), here on the controlled joints with MuJoCo's site
jacobian. A control step of ``dt`` seconds runs up to ``max_iterations`` solves of
``substep_dt = dt / max_iterations`` each, so no joint moves more than ``v_max * dt`` in a step
nor leaves its range.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from homer_client.geometry import matrix_to_quat, quat_normalize
from homer_client.vocabulary import CONTROL_MODE_NAMES, ControlMode

from homer_wbc.config import WbcConfig
from homer_wbc.frame_error import frame_error_and_jlog
from homer_wbc.limits import CollisionRows, collision_geom_groups, collision_pairs, joint_position_limits
from homer_wbc.qp import make_qp_backend
from homer_wbc.robot_model import BASE_JOINTS, CONTROLLED_JOINTS, EE_SITE

MAX_COLLISION_HALVINGS = 10
_ROTATION_TOLERANCE = 1e-6  # how far a 4x4 target's rotation block may be from a rotation matrix


class WbcSolverError(RuntimeError):
    """The QP solver found no solution (zero motion is feasible inside the joint limits, so this
    means numerical trouble or an input ``q`` far outside its limits with collisions active)."""


@dataclass(frozen=True)
class SolveResult:
    """One control step.

    ``q_command``: joint positions (10,) to command, ``CONTROLLED_JOINTS`` order;
    ``converged``: the frame error's translation and rotation parts are below the tolerances;
    ``position_error_m``: distance from ``pinch_site`` at ``q_command`` to the target position;
    ``orientation_error_rad``: angle between the site and target orientations at ``q_command``;
    ``iterations``: QP solves run (0 when the input ``q`` already meets the target);
    ``collision_halvings``: how many times a sub-step was halved to keep the collision margin.
    """

    q_command: np.ndarray
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    iterations: int
    collision_halvings: int = 0


def target_to_wxyz_xyz(target_pose: object) -> np.ndarray:
    """A target pose as mink's ``wxyz_xyz`` (7,) array.

    Accepts ``(position (3,), quaternion wxyz (4,))``, a (7,) array ``[x y z qw qx qy qz]`` or a
    4x4 homogeneous matrix, all in the world frame. The quaternion is normalised; a zero,
    non-finite or malformed pose raises ``ValueError``.
    """
    if isinstance(target_pose, (tuple, list)) and len(target_pose) == 2:
        position = np.asarray(target_pose[0], dtype=np.float64)
        quaternion = np.asarray(target_pose[1], dtype=np.float64)
        if position.shape != (3,):
            raise ValueError(f"target position must have 3 values, got shape {position.shape}")
    else:
        array = np.asarray(target_pose, dtype=np.float64)
        if array.shape == (7,):
            position, quaternion = array[:3], array[3:]
        elif array.shape == (4, 4):
            if not np.all(np.isfinite(array)):
                raise ValueError("target pose matrix has non-finite values")
            if not np.allclose(array[3], [0.0, 0.0, 0.0, 1.0], atol=_ROTATION_TOLERANCE):
                raise ValueError(f"target pose matrix's last row must be [0 0 0 1], got {array[3]}")
            rotation = array[:3, :3]
            if (
                not np.allclose(rotation.T @ rotation, np.eye(3), atol=_ROTATION_TOLERANCE)
                or np.linalg.det(rotation) <= 0
            ):
                raise ValueError("target pose matrix's upper-left 3x3 block is not a rotation")
            position, quaternion = array[:3, 3], matrix_to_quat(rotation)
        else:
            raise ValueError(
                "target pose must be (position(3,), quaternion(4,)), a (7,) array [x y z qw qx qy qz] "
                f"or a 4x4 matrix, got shape {array.shape}"
            )
    if not np.all(np.isfinite(position)):
        raise ValueError("target position has non-finite values")
    quaternion = quat_normalize(quaternion)  # ValueError on a zero / non-finite / wrong-size quaternion
    return np.concatenate([quaternion, position])


def converged(error: np.ndarray, config: WbcConfig) -> bool:
    """Both parts of a frame error (translation, rotation) below the config's tolerances."""
    e0, e1, e2, e3, e4, e5 = error.tolist()
    return (
        e0 * e0 + e1 * e1 + e2 * e2 < config.position_tolerance_m**2
        and e3 * e3 + e4 * e4 + e5 * e5 < config.orientation_tolerance_rad**2
    )


def _as_slice(indices: np.ndarray) -> slice | np.ndarray:
    """A slice for consecutive indices (numpy views, no copies), else the index array."""
    if indices.size and np.all(np.diff(indices) == 1):
        return slice(int(indices[0]), int(indices[-1]) + 1)
    return indices


@dataclass(frozen=True)
class _ModeData:
    """Per-mode constants: which controlled joints are QP variables and their fixed QP terms."""

    active: slice  # into the 10 controlled joints
    dofs: slice | np.ndarray  # the MuJoCo dofs of the active joints
    size: int
    gain_limits: np.ndarray  # (2, size): configuration-limit gain * (lower, upper) joint limits
    step_bound: np.ndarray  # (2, size): velocity limit * substep_dt, both rows
    neg_step_bound: np.ndarray
    regularization: np.ndarray  # posture / damping Hessian diagonal + qp_damping
    posture_weight: np.ndarray  # posture_cost² on arm joints, 0 on base joints
    retract: np.ndarray


class WholeBodyController:
    """Whole-body IK for TidyBot++ on a MuJoCo model with the robot's joint and site names.

    Moves only ``CONTROLLED_JOINTS`` (3 base + 7 arm, found by name, so the project's model and the
    published TidyBot++ model both work); every other joint (the gripper's) stays at ``qpos0`` and
    does not move ``pinch_site``. In ``arm_only`` mode the base joints are not QP variables. Stateless
    between calls (the caller sends ``q``), but it owns one ``MjData`` and solver scratch buffers:
    not thread-safe, use one controller per thread.
    """

    def __init__(self, model: mujoco.MjModel, config: WbcConfig | None = None):
        self.config = config if config is not None else WbcConfig()
        cfg = self.config
        self._model = model
        self._data = mujoco.MjData(model)
        joint_ids = []
        for name in CONTROLLED_JOINTS:
            joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            if joint_id < 0:
                raise ValueError(f"the model has no joint named {name!r}")
            if int(model.jnt_type[joint_id]) not in (
                int(mujoco.mjtJoint.mjJNT_HINGE),
                int(mujoco.mjtJoint.mjJNT_SLIDE),
            ):
                raise ValueError(f"joint {name!r} must be a hinge or a slide joint")
            joint_ids.append(joint_id)
        self._site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        if self._site_id < 0:
            raise ValueError(f"the model has no site named {EE_SITE!r}")
        joint_id_array = np.array(joint_ids)
        dof_adr = model.jnt_dofadr[joint_id_array]

        self.joint_names: tuple[str, ...] = CONTROLLED_JOINTS
        self.ee_site: str = EE_SITE
        self.dt: float = cfg.dt
        self.lower, self.upper = joint_position_limits(model, joint_id_array)
        self.velocity_limit = np.array([*cfg.base_velocity_limit, *cfg.arm_velocity_limit])
        self.retract_q = np.array(cfg.retract_q)
        self._control_bound = self.velocity_limit * cfg.dt

        n_base = len(BASE_JOINTS)
        posture_weight = np.zeros(10)
        posture_weight[n_base:] = cfg.posture_cost**2
        regularization = posture_weight + cfg.qp_damping
        regularization[:n_base] += cfg.base_damping_cost**2
        step_bound = self.velocity_limit * cfg.substep_dt
        gain = cfg.configuration_limit_gain
        self._modes: dict[str, _ModeData] = {}
        for mode, active in ((ControlMode.WHOLE_BODY, slice(0, 10)), (ControlMode.ARM_ONLY, slice(n_base, 10))):
            self._modes[mode] = _ModeData(
                active=active,
                dofs=_as_slice(dof_adr[active]),
                size=active.stop - active.start,
                gain_limits=gain * np.stack([self.lower[active], self.upper[active]]),
                step_bound=np.stack([step_bound[active]] * 2),
                neg_step_bound=-np.stack([step_bound[active]] * 2),
                regularization=regularization[active],
                posture_weight=posture_weight[active],
                retract=self.retract_q[active],
            )
        self._cost = np.array([cfg.position_cost] * 3 + [cfg.orientation_cost] * 3)
        self._neg_cost_column = -self._cost[:, None]
        self._qp = make_qp_backend(cfg.solver, cfg.solver_settings())
        self._collision: CollisionRows | None = None
        if cfg.collision_avoidance:
            arm_ids, base_ids = collision_geom_groups(model, cfg)
            self._collision = CollisionRows(model, collision_pairs(model, arm_ids, base_ids), joint_id_array, cfg)

        # Views into MjData (its arrays never move) and scratch buffers.
        self._qpos_controlled = _as_slice(model.jnt_qposadr[joint_id_array])
        self._qpos = self._data.qpos
        self._site_xpos = self._data.site_xpos[self._site_id]
        self._site_xmat = self._data.site_xmat[self._site_id]
        self._jacobian = np.zeros((6, model.nv))
        self._weight = np.zeros((6, 6))
        self._body_rotation = np.zeros((6, 6))  # blockdiag(R^T, R^T): world-aligned to body jacobian
        self._motion = np.zeros(10)  # |dq| of one sub-step, for the collision distance bounds

    # Forward kinematics --------------------------------------------------------------------

    def _check_q(self, q: object) -> np.ndarray:
        q_array = np.asarray(q, dtype=np.float64)
        if q_array.shape != (10,):
            raise ValueError(f"q must have 10 values ({', '.join(CONTROLLED_JOINTS)}), got shape {q_array.shape}")
        if not np.all(np.isfinite(q_array)):
            raise ValueError("q has non-finite values")
        return q_array.copy()

    def _kinematics(self, q: np.ndarray) -> None:
        """Site pose and jacobian quantities (``mj_kinematics`` + ``mj_comPos``) at ``q``."""
        self._qpos[self._qpos_controlled] = q
        mujoco.mj_kinematics(self._model, self._data)
        mujoco.mj_comPos(self._model, self._data)

    def ee_pose(self, q: object) -> tuple[np.ndarray, np.ndarray]:
        """World pose of ``pinch_site`` at ``q``: ``(position (3,), quaternion wxyz (4,))``."""
        self._kinematics(self._check_q(q))
        return self._site_xpos.copy(), matrix_to_quat(self._site_xmat.reshape(3, 3))

    # Solve -------------------------------------------------------------------------------

    def solve(self, q: object, target_pose: object, mode: str = ControlMode.WHOLE_BODY) -> SolveResult:
        """One control step from the current joint positions ``q`` (10,) toward ``target_pose``
        (world frame; see ``target_to_wxyz_xyz``). ``mode``: ``"whole_body"`` or ``"arm_only"``.

        Each solve integrates its velocity over ``substep_dt`` (Euler), so its velocity box is
        ``v_max * substep_dt`` and the step's total motion stays within ``v_max * dt`` of ``q``
        however many solves run. Small sub-steps keep every linearisation (collision distance,
        SE(3) error) local; letting the first solve use the whole budget converges in fewer solves
        but extrapolates past the collision detection distance. The configuration limit (gain 0.95)
        keeps each sub-step in the joint range; a final clip to ``[q - v_max dt, q + v_max dt]``
        intersected with the range removes solver round-off (it never moves a joint toward a limit).
        """
        mode_data = self._modes.get(mode) if isinstance(mode, str) else None
        if mode_data is None:
            raise ValueError(f"mode must be one of {list(CONTROL_MODE_NAMES)}, got {mode!r}")
        q_input = self._check_q(q)
        target = target_to_wxyz_xyz(target_pose)
        cfg = self.config
        model, data = self._model, self._data
        site, site_xpos, site_xmat = self._site_id, self._site_xpos, self._site_xmat
        jacobian, weight, body_rotation = self._jacobian, self._weight, self._body_rotation
        jacobian_position, jacobian_rotation = jacobian[:3], jacobian[3:]
        cost, neg_cost_column, lm_damping = self._cost, self._neg_cost_column, cfg.lm_damping
        active, dofs, diagonal = mode_data.active, mode_data.dofs, slice(None, None, mode_data.size + 1)
        gain = cfg.configuration_limit_gain
        qp, collision = self._qp, self._collision

        q_now = q_input.copy()
        q_active = q_now[active]  # a view: updating it updates q_now
        self._kinematics(q_now)
        error, jlog = frame_error_and_jlog(target, site_xmat, site_xpos)
        if collision is not None:
            collision.start(data)
        iterations = backtracks = 0
        while iterations < cfg.max_iterations and not converged(error, cfg):
            # Task jacobian J_e = -jlog @ blockdiag(R^T, R^T) @ J_world; weighted W = diag(cost) J_e.
            mujoco.mj_jacSite(model, data, jacobian_position, jacobian_rotation, site)
            rotation_t = site_xmat.reshape(3, 3).T
            body_rotation[:3, :3] = rotation_t
            body_rotation[3:, 3:] = rotation_t
            np.dot(jlog, body_rotation, out=weight)
            weight *= neg_cost_column
            W = weight @ jacobian[:, dofs]
            weighted_error = cost * error  # minus mink's weighted error
            H = W.T @ W
            H.ravel()[diagonal] += mode_data.regularization + lm_damping * float(weighted_error @ weighted_error)
            c = weighted_error @ W
            c += mode_data.posture_weight * (q_active - mode_data.retract)
            # Box (rows: lower, upper): the sub-step velocity limit clipping mink's configuration limit.
            box = mode_data.gain_limits - gain * q_active
            np.maximum(box, mode_data.neg_step_bound, out=box)
            np.minimum(box, mode_data.step_bound, out=box)
            rows = collision.rows(data, dofs) if collision is not None else None
            dq = qp.solve(H, c, box[0], box[1]) if rows is None else qp.solve(H, c, box[0], box[1], rows[0], rows[1])
            if dq is None:
                raise WbcSolverError(f"QP solver {qp.name!r} found no solution at iteration {iterations + 1}")
            if collision is None:
                q_active += dq
                self._kinematics(q_now)
            else:
                backtracks += self._step_keeping_distance(q_now, active, dq)
            error, jlog = frame_error_and_jlog(target, site_xmat, site_xpos)
            iterations += 1

        q_command = np.clip(
            q_now,
            np.clip(self.lower, q_input - self._control_bound, q_input + self._control_bound),
            np.clip(self.upper, q_input - self._control_bound, q_input + self._control_bound),
        )
        if (q_command != q_now).any():
            self._kinematics(q_command)
            error, _ = frame_error_and_jlog(target, site_xmat, site_xpos)
        return SolveResult(
            q_command=q_command,
            converged=converged(error, cfg),
            position_error_m=float(np.linalg.norm(target[4:] - site_xpos)),
            orientation_error_rad=float(np.linalg.norm(error[3:])),
            iterations=iterations,
            collision_halvings=backtracks,
        )

    def _step_keeping_distance(self, q_now: np.ndarray, active: slice, dq: np.ndarray) -> int:
        """Move ``q_now[active]`` by ``dq``, halving ``dq`` while the step would bring a geom pair
        from at least ``d_min`` apart to less (at most ``MAX_COLLISION_HALVINGS``
        times, then no motion). Returns the number of halvings.

        mink's collision limit bounds only each pair's two nearest points, so flat faces (the palm
        over the base top) can turn into the margin at first order; this check, which mink's loop
        lacks, keeps pairs that start at least ``d_min`` apart (``mj_geomDistance``) at least that
        far. Without a halving the two loops compute the same step.
        """
        collision = self._collision
        assert collision is not None
        before = collision.snapshot()
        q_before = q_now[active].copy()
        motion = self._motion  # zero outside ``active``
        for halvings in range(MAX_COLLISION_HALVINGS + 1):
            q_now[active] = q_before + dq
            motion[active] = np.abs(dq)
            collision.advance(motion)
            self._kinematics(q_now)
            collision.measure(self._data)
            if collision.step_is_safe(before):
                motion[active] = 0.0
                return halvings
            collision.restore(before)
            dq = 0.5 * dq
        q_now[active] = q_before
        motion[active] = 0.0
        self._kinematics(q_now)
        collision.measure(self._data)
        return MAX_COLLISION_HALVINGS + 1
