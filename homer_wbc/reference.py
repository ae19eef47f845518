"""The controller's problem solved the plain way: ``mink.solve_ik`` in a loop.

The yardstick of ``homer bench wbc`` and of the controller's equivalence tests: the same
``WbcConfig`` as mink tasks and limits, then up to ``max_iterations`` rounds of
``solve_ik(dt=substep_dt)`` + ``integrate_inplace`` with the controller's early stop.
"""

from __future__ import annotations

import copy

import mink
import mujoco
import numpy as np
from homer_client.vocabulary import ControlMode

from homer_wbc.config import WbcConfig
from homer_wbc.controller import SolveResult, converged, target_to_wxyz_xyz
from homer_wbc.limits import collision_geom_groups
from homer_wbc.robot_model import ARM_JOINTS, BASE_JOINTS, CONTROLLED_JOINTS, EE_SITE

_PAIRING_BIT = 1 << 30  # a contype/conaffinity bit the models here leave unused


class MinkReferenceLoop:
    """``solve(q, target_pose, mode)`` with the controller's contract, through ``mink.solve_ik``.

    ``FrameTask`` (``lm_damping``), ``PostureTask`` toward the retract pose, ``DampingTask`` on the
    base, ``ConfigurationLimit``, ``VelocityLimit`` (zero for the gripper's joints, and the base's in
    ``arm_only`` mode), optionally ``CollisionAvoidanceLimit``. Two adaptations keep mink on the
    controller's exact problem (``homer_wbc.limits``): the collision limit's gain is
    ``gain * substep_dt`` (mink divides its bound by ``dt``), and it runs on a copy of the model whose
    arm/base collision geoms share an extra contype/conaffinity bit, so mink keeps the same pairs.
    """

    def __init__(self, model: mujoco.MjModel, config: WbcConfig | None = None):
        self.config = config if config is not None else WbcConfig()
        cfg = self.config
        model = copy.copy(model)
        self._qpos_adr = np.array([model.jnt_qposadr[model.joint(name).id] for name in CONTROLLED_JOINTS])
        dof_adr = np.array([model.jnt_dofadr[model.joint(name).id] for name in CONTROLLED_JOINTS])
        n_base = len(BASE_JOINTS)

        self.frame_task = mink.FrameTask(
            frame_name=EE_SITE,
            frame_type="site",
            position_cost=cfg.position_cost,
            orientation_cost=cfg.orientation_cost,
            lm_damping=cfg.lm_damping,
        )
        posture_cost = np.zeros(model.nv)
        posture_cost[dof_adr[n_base:]] = cfg.posture_cost
        self.posture_task = mink.PostureTask(model, cost=posture_cost)
        posture_target = model.qpos0.copy()
        posture_target[self._qpos_adr] = cfg.retract_q
        self.posture_task.set_target(posture_target)
        damping_cost = np.zeros(model.nv)
        damping_cost[dof_adr[:n_base]] = cfg.base_damping_cost
        self.damping_task = mink.DampingTask(model, damping_cost)
        self.tasks = [self.frame_task, self.posture_task, self.damping_task]

        shared_limits: list[mink.Limit] = [mink.ConfigurationLimit(model, gain=cfg.configuration_limit_gain)]
        self.collision_limit: mink.CollisionAvoidanceLimit | None = None
        if cfg.collision_avoidance:
            arm_ids, base_ids = collision_geom_groups(model, cfg)
            for geom_id in (*arm_ids, *base_ids):
                model.geom_contype[geom_id] |= _PAIRING_BIT
                model.geom_conaffinity[geom_id] |= _PAIRING_BIT
            self.collision_limit = mink.CollisionAvoidanceLimit(
                model,
                geom_pairs=[(list(arm_ids), list(base_ids))],
                gain=cfg.collision_gain * cfg.substep_dt,
                minimum_distance_from_collisions=cfg.collision_min_distance_m,
                collision_detection_distance=cfg.collision_detection_distance_m,
            )
            shared_limits.append(self.collision_limit)
        velocity = dict(zip(CONTROLLED_JOINTS, [*cfg.base_velocity_limit, *cfg.arm_velocity_limit]))
        frozen = {model.joint(j).name: 0.0 for j in range(model.njnt) if model.joint(j).name not in CONTROLLED_JOINTS}
        arm_velocity = {name: velocity[name] for name in ARM_JOINTS}
        self.limits = {
            "whole_body": shared_limits + [mink.VelocityLimit(model, {**velocity, **frozen})],
            "arm_only": shared_limits
            + [mink.VelocityLimit(model, {**arm_velocity, **frozen, **dict.fromkeys(BASE_JOINTS, 0.0)})],
        }
        self._solver_settings = cfg.solver_settings()
        self.model = model
        self.configuration = mink.Configuration(model)

    def solve(self, q: np.ndarray, target_pose: object, mode: str = ControlMode.WHOLE_BODY) -> SolveResult:
        ControlMode.parse(mode)
        cfg = self.config
        q_full = self.model.qpos0.copy()
        q_full[self._qpos_adr] = np.asarray(q, dtype=np.float64)
        configuration = self.configuration
        configuration.update(q_full)
        target = target_to_wxyz_xyz(target_pose)
        self.frame_task.set_target(mink.SE3(wxyz_xyz=target))
        error = self.frame_task.compute_error(configuration)
        iterations = 0
        while iterations < cfg.max_iterations and not converged(error, cfg):
            velocity = mink.solve_ik(
                configuration,
                self.tasks,
                cfg.substep_dt,
                cfg.solver,
                damping=cfg.qp_damping,
                limits=self.limits[mode],
                **self._solver_settings,
            )
            configuration.integrate_inplace(velocity, cfg.substep_dt)
            error = self.frame_task.compute_error(configuration)
            iterations += 1
        site_position = configuration.data.site(EE_SITE).xpos
        return SolveResult(
            q_command=configuration.q[self._qpos_adr],
            converged=converged(error, cfg),
            position_error_m=float(np.linalg.norm(target[4:] - site_position)),
            orientation_error_rad=float(np.linalg.norm(error[3:])),
            iterations=iterations,
        )
