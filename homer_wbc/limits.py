"""Joint limits and arm-versus-base collision avoidance as linear constraints on one IK step.

One QP solve moves the joints by ``dq`` (a displacement over ``substep_dt`` seconds); with mink's
semantics:

- joint velocity (``mink.VelocityLimit``): ``|dq| <= b``, ``b = v_max * substep_dt``;
- joint position (``mink.ConfigurationLimit``): ``gain (q_min - q) <= dq <= gain (q_max - q)``;
  the two combine into the box ``[clip(gain (q_min - q), -b, b), clip(gain (q_max - q), -b, b)]``,
  their intersection inside the range, a return toward it no faster than ``b`` outside;
- collision avoidance (``mink.CollisionAvoidanceLimit``): for every arm/base geom pair closer
  than ``d_det``, with ``d`` their distance, ``n`` the unit normal from the nearest point on geom 1
  to the one on geom 2 and ``J_i`` the translational jacobian there,
  ``-n^T (J_2 - J_1) dq <= gain (d - d_min)`` (``<= 0`` once ``d <= d_min``). This is mink's
  velocity bound ``gain (d - d_min) / dt`` for a displacement, so ``homer_wbc.reference`` passes
  ``gain * substep_dt`` as mink's gain.
"""

from __future__ import annotations

import mujoco
import numpy as np

from homer_wbc.config import WbcConfig
from homer_wbc.robot_model import ARM_COLLISION_GEOMS, ARM_JOINTS, BASE_COLLISION_GEOMS, BASE_JOINTS


def joint_position_limits(model: mujoco.MjModel, joint_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` of the joints ``joint_ids``; ``-inf`` / ``+inf`` for unlimited joints."""
    limited = model.jnt_limited[joint_ids].astype(bool)
    lower = np.where(limited, model.jnt_range[joint_ids, 0], -np.inf)
    upper = np.where(limited, model.jnt_range[joint_ids, 1], np.inf)
    return lower, upper


def _collision_enabled(model: mujoco.MjModel, geom_id: int) -> bool:
    return bool(model.geom_contype[geom_id] or model.geom_conaffinity[geom_id])


def _in_subtree(model: mujoco.MjModel, body_id: int, root_id: int) -> bool:
    while body_id > 0:
        if body_id == root_id:
            return True
        body_id = int(model.body_parentid[body_id])
    return False


def _geom_ids(model: mujoco.MjModel, names: tuple[str, ...]) -> tuple[int, ...]:
    ids = []
    for name in names:
        geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if geom_id < 0:
            raise ValueError(f"collision avoidance: the model has no geom named {name!r}")
        ids.append(geom_id)
    return tuple(ids)


def collision_geom_groups(model: mujoco.MjModel, config: WbcConfig) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """Geom ids ``(arm_and_gripper, base_and_camera_mounts)`` kept apart by collision avoidance.

    Names in ``config`` win. Otherwise ``robot_model.ARM_COLLISION_GEOMS`` /
    ``BASE_COLLISION_GEOMS`` when the model names all of those geoms (the project's model), and
    else (models with unnamed geoms, such as the published TidyBot++ MJCF) the collision-enabled
    geoms (``contype`` or ``conaffinity`` non-zero) of the bodies in the subtree of ``joint_1``'s
    body, against those of the bodies welded to ``joint_x``'s body.
    """
    groups = []
    for names, defaults, anchor_joint, in_group in (
        (config.arm_collision_geoms, ARM_COLLISION_GEOMS, ARM_JOINTS[0], "subtree"),
        (config.base_collision_geoms, BASE_COLLISION_GEOMS, BASE_JOINTS[0], "weld"),
    ):
        if names is not None:
            groups.append(_geom_ids(model, names))
            continue
        if all(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0 for name in defaults):
            groups.append(_geom_ids(model, defaults))
            continue
        anchor_body = int(model.jnt_bodyid[model.joint(anchor_joint).id])
        ids = []
        for geom_id in range(model.ngeom):
            body = int(model.geom_bodyid[geom_id])
            if in_group == "subtree":
                member = _in_subtree(model, body, anchor_body)
            else:
                member = model.body_weldid[body] == model.body_weldid[anchor_body]
            if member and _collision_enabled(model, geom_id):
                ids.append(geom_id)
        groups.append(tuple(ids))
    arm_ids, base_ids = groups
    if not arm_ids or not base_ids:
        raise ValueError("collision avoidance: found no arm or no base collision geoms in the model")
    return arm_ids, base_ids


def collision_pairs(
    model: mujoco.MjModel, arm_ids: tuple[int, ...], base_ids: tuple[int, ...]
) -> list[tuple[int, int]]:
    """Geom pairs ``(min_id, max_id)`` of ``arm_ids x base_ids``, filtered like mink's
    ``CollisionAvoidanceLimit`` except for the contype/conaffinity test.

    Dropped, as mink does: geoms on one weld (bodies with no joint between them) and geoms whose
    welds are parent and child. Kept, unlike mink: pairs whose contype/conaffinity bits would not
    collide in simulation -- the project's model gives the base its own collision bits precisely
    so that the arm is kept off the base by this controller rather than by contacts.
    """
    weld = model.body_weldid
    parent_weld = weld[model.body_parentid[weld]]
    pairs = set()
    for arm in arm_ids:
        for base in base_ids:
            weld_a, weld_b = weld[model.geom_bodyid[arm]], weld[model.geom_bodyid[base]]
            if weld_a == weld_b:
                continue
            if weld_a == parent_weld[weld_b] or weld_b == parent_weld[weld_a]:
                continue
            pairs.add((min(arm, base), max(arm, base)))
    return sorted(pairs)


def _ancestors(model: mujoco.MjModel, body_id: int) -> list[int]:
    """``body_id`` and its ancestors up to (not including) the world body."""
    chain = []
    while body_id > 0:
        chain.append(body_id)
        body_id = int(model.body_parentid[body_id])
    return chain


def pair_motion_bounds(model: mujoco.MjModel, pairs: list[tuple[int, int]], joint_ids: np.ndarray) -> np.ndarray:
    """``B`` (pairs, joints) such that moving the joints by ``dq`` changes each pair's distance
    by at most ``B @ |dq|``, whatever the configuration.

    A joint upstream of both geoms moves them rigidly together (their distance is unchanged); a
    joint upstream of neither does not move them. A joint upstream of one geom moves its points
    by at most ``|dq|`` (slide) or ``r |dq|`` (hinge), with ``r`` a configuration-independent
    bound on their distance to the joint axis: the joint's offset in its body, plus the lengths
    of the body offsets down to the geom's body, plus the geom's offset and bounding radius.
    """
    bounds = np.zeros((len(pairs), len(joint_ids)))
    for p, pair in enumerate(pairs):
        chains = [_ancestors(model, int(model.geom_bodyid[g])) for g in pair]
        for j, joint_id in enumerate(joint_ids):
            joint_body = int(model.jnt_bodyid[joint_id])
            moved = [joint_body in chain for chain in chains]
            if moved[0] == moved[1]:
                continue
            geom = pair[0] if moved[0] else pair[1]
            if int(model.jnt_type[joint_id]) == int(mujoco.mjtJoint.mjJNT_SLIDE):
                bounds[p, j] = 1.0
                continue
            chain = chains[0] if moved[0] else chains[1]
            below = chain[: chain.index(joint_body)]  # bodies strictly below the joint's body
            bounds[p, j] = (
                np.linalg.norm(model.jnt_pos[joint_id])
                + sum(np.linalg.norm(model.body_pos[b]) for b in below)
                + np.linalg.norm(model.geom_pos[geom])
                + model.geom_rbound[geom]
            )
    return bounds


class CollisionRows:
    """Collision-avoidance rows ``G dq <= h`` and distance checks along one solve's sub-steps.

    Per solve: ``start`` at the input configuration; then, at every configuration reached
    (``data`` after ``mj_kinematics`` + ``mj_comPos``), ``measure`` the pairs that may be in
    range; ``rows`` gives the QP rows there, ``step_is_safe`` tells whether the last step kept
    every pair that was at least ``d_min`` apart at least ``d_min`` apart. ``advance`` takes each
    step's joint motion, ``snapshot`` / ``restore`` undo a rejected step.

    Only pairs that may be within the detection distance reach the narrow phase
    (``mj_geomDistance``): every pair keeps a lower bound on its distance -- from bounding spheres
    at the start, then exact distances, minus ``pair_motion_bounds @ |dq|`` after every step. A
    skipped pair is provably out of range and would produce no row, so the rows are mink's.
    """

    def __init__(self, model: mujoco.MjModel, pairs: list[tuple[int, int]], joint_ids: np.ndarray, config: WbcConfig):
        self.pairs = pairs
        self._model = model
        self._geom1 = np.array([p[0] for p in pairs], dtype=int)
        self._geom2 = np.array([p[1] for p in pairs], dtype=int)
        self._pair_list = [(g1, g2, int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])) for g1, g2 in pairs]
        rbound1, rbound2 = model.geom_rbound[self._geom1], model.geom_rbound[self._geom2]
        self._rbound_sum = rbound1 + rbound2
        self._unbounded = (rbound1 <= 0) | (rbound2 <= 0)  # planes and height fields: always tested
        self._motion_bounds = pair_motion_bounds(model, pairs, joint_ids)
        self._gain = config.collision_gain
        self._min_distance = config.collision_min_distance_m
        self._detection_distance = config.collision_detection_distance_m
        # Narrow-phase queries report distances up to twice the detection distance, so a pair
        # found just out of range is not queried again at the next step.
        self._query_distance = 2.0 * config.collision_detection_distance_m
        count = len(pairs)
        self._lower_bounds = np.zeros(count)
        self._distances = np.full(count, np.inf)  # last measured distance (inf: not in range)
        self._fromto = np.zeros((count, 6))
        self._measured: list[int] = []  # pairs measured at the current configuration
        self._normal = np.zeros(3)
        self._jac1 = np.zeros((3, model.nv))
        self._jac2 = np.zeros((3, model.nv))
        self._rows = np.zeros((count, model.nv))
        self._bounds = np.zeros(count)

    def start(self, data: mujoco.MjData) -> None:
        """Lower bounds from bounding spheres at the solve's input configuration, then ``measure``."""
        diff = data.geom_xpos[self._geom1] - data.geom_xpos[self._geom2]
        np.subtract(np.sqrt(np.einsum("ij,ij->i", diff, diff)), self._rbound_sum, out=self._lower_bounds)
        self._lower_bounds[self._unbounded] = -np.inf
        self._distances.fill(np.inf)
        self.measure(data)

    def advance(self, dq_abs: np.ndarray) -> None:
        """Account for a step that moved the controlled joints by ``|dq|`` (10,)."""
        self._lower_bounds -= self._motion_bounds @ dq_abs

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """State before a step, for ``restore`` and ``step_is_safe``."""
        return self._lower_bounds.copy(), self._distances.copy()

    def restore(self, snapshot: tuple[np.ndarray, np.ndarray]) -> None:
        self._lower_bounds[:], self._distances[:] = snapshot

    def measure(self, data: mujoco.MjData) -> None:
        """Distances and nearest points of the pairs that may be within the detection distance."""
        model, query, detection = self._model, self._query_distance, self._detection_distance
        lower_bounds, distances, fromto = self._lower_bounds, self._distances, self._fromto
        measured = np.nonzero(lower_bounds < detection)[0].tolist()
        for index in measured:
            geom1, geom2, _, _ = self._pair_list[index]
            distance = mujoco.mj_geomDistance(model, data, geom1, geom2, query, fromto[index])
            lower_bounds[index] = distance
            distances[index] = distance if distance < detection else np.inf
        self._measured = measured

    def step_is_safe(self, before: tuple[np.ndarray, np.ndarray]) -> bool:
        """Whether no pair measured now has crossed into ``d_min`` (from at least ``d_min``
        before the step to less now). Pairs already inside are left to their QP rows.

        One row per pair bounds the approach of its two nearest points only: where flat faces meet
        (the palm over the base top, a link along a camera mount) a step can turn another point of
        the face past ``d_min`` at first order. The controller rejects such a step with this check.
        """
        distances_before = before[1]
        floor = self._min_distance
        for index in self._measured:
            if self._distances[index] < floor <= distances_before[index]:
                return False
        return True

    def rows(self, data: mujoco.MjData, dofs: slice | np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``(G, h)`` at the measured configuration, restricted to the columns ``dofs``; ``None``
        when no pair is within the detection distance."""
        model = self._model
        normal, jac1, jac2, rows, bounds = self._normal, self._jac1, self._jac2, self._rows, self._bounds
        min_distance, gain = self._min_distance, self._gain
        count = 0
        for index in self._measured:
            distance = self._distances[index]
            if distance == np.inf:
                continue
            _, _, body1, body2 = self._pair_list[index]
            fromto = self._fromto[index]
            normal[:] = fromto[3:] - fromto[:3]
            mujoco.mju_normalize3(normal)
            mujoco.mj_jac(model, data, jac2, None, fromto[3:], body2)
            mujoco.mj_jac(model, data, jac1, None, fromto[:3], body1)
            jac2 -= jac1
            row = rows[count]
            np.dot(normal, jac2, out=row)
            if distance >= 0:
                row *= -1.0
            bounds[count] = gain * (distance - min_distance) if distance > min_distance else 0.0
            count += 1
        if count == 0:
            return None
        return rows[:count, dofs], bounds[:count].copy()
