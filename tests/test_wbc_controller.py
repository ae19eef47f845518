"""The whole-body controller on the project's model: reaching, limits, modes, collision margin,
input errors, and equivalence with mink (its frame task, its collision limit, its solve_ik loop)."""

from __future__ import annotations

import mink
import mujoco
import numpy as np
import pytest
from homer_client.geometry import pose_to_matrix, quat_multiply, yaw_to_quat

from homer_wbc.config import WbcConfig
from homer_wbc.controller import WholeBodyController, target_to_wxyz_xyz
from homer_wbc.frame_error import _native_error_and_jlog, _numpy_error_and_jlog
from homer_wbc.limits import CollisionRows, collision_geom_groups, collision_pairs, pair_motion_bounds
from homer_wbc.reference import MinkReferenceLoop
from homer_wbc.robot_model import CONTROLLED_JOINTS, HOME_Q, RETRACT_Q, load_robot_model

FLIP_X = np.array([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_robot_model()


@pytest.fixture(scope="module")
def wbc(model) -> WholeBodyController:
    return WholeBodyController(model)


@pytest.fixture(scope="module")
def wbc_collision(model) -> WholeBodyController:
    return WholeBodyController(model, WbcConfig(collision_avoidance=True))


def random_start(wbc: WholeBodyController, rng: np.random.Generator) -> np.ndarray:
    q = wbc.retract_q + rng.normal(0.0, 0.3, 10)
    q[:3] = rng.uniform([-1.0, -1.0, -np.pi], [1.0, 1.0, np.pi])
    return np.clip(q, wbc.lower + 0.02, wbc.upper - 0.02)


def reachable_target(
    wbc: WholeBodyController, q: np.ndarray, rng: np.random.Generator, scale: float, arm_only: bool = False
):
    q_goal = q + rng.uniform(-scale, scale, 10)
    if arm_only:
        q_goal[:3] = q[:3]
    q_goal = np.clip(q_goal, wbc.lower + 0.02, wbc.upper - 0.02)
    return wbc.ee_pose(q_goal)


def track(wbc: WholeBodyController, q: np.ndarray, target, mode: str, steps: int):
    """Feed ``q_command`` back for ``steps`` control steps; check the per-step limits on the way."""
    result = None
    for _ in range(steps):
        result = wbc.solve(q, target, mode=mode)
        assert_step_within_limits(wbc, q, result.q_command)
        q = result.q_command
    return q, result


def assert_step_within_limits(wbc: WholeBodyController, q: np.ndarray, q_command: np.ndarray) -> None:
    assert q_command.shape == (10,) and np.all(np.isfinite(q_command))
    assert np.all(q_command >= wbc.lower) and np.all(q_command <= wbc.upper)
    assert np.all(np.abs(q_command - q) <= wbc.velocity_limit * wbc.dt + 1e-12)


def test_api_properties(wbc, model):
    assert wbc.joint_names == CONTROLLED_JOINTS
    assert wbc.ee_site == "pinch_site"
    assert wbc.dt == pytest.approx(0.1)
    np.testing.assert_allclose(wbc.retract_q, RETRACT_Q)
    np.testing.assert_allclose(wbc.velocity_limit[:3], [0.5, 0.5, np.pi / 2])
    np.testing.assert_allclose(wbc.velocity_limit[3:], np.deg2rad([80, 80, 80, 80, 140, 140, 140]))
    joint_2 = model.joint("joint_2")
    assert wbc.lower[4] == pytest.approx(joint_2.range[0]) and wbc.upper[4] == pytest.approx(joint_2.range[1])
    assert np.isinf(wbc.lower[0]) and np.isinf(wbc.upper[3])  # base x and joint_1 are unlimited
    data = mujoco.MjData(model)
    data.qpos[:10] = HOME_Q
    mujoco.mj_kinematics(model, data)
    position, quaternion = wbc.ee_pose(HOME_Q)
    np.testing.assert_allclose(position, data.site("pinch_site").xpos, atol=1e-12)
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, quaternion)
    np.testing.assert_allclose(rotation, data.site("pinch_site").xmat, atol=1e-9)


@pytest.mark.parametrize("mode", ["whole_body", "arm_only"])
def test_reaches_reachable_targets(wbc, mode):
    rng = np.random.default_rng(1 if mode == "whole_body" else 2)
    for _ in range(6):
        q = random_start(wbc, rng)
        target = reachable_target(wbc, q, rng, 0.4, arm_only=mode == "arm_only")
        q_final, result = track(wbc, q, target, mode, steps=25)
        assert result.position_error_m < 1e-3, result
        assert result.orientation_error_rad < 1e-2, result
        position, _ = wbc.ee_pose(q_final)
        assert np.linalg.norm(position - target[0]) < 1e-3
        if mode == "arm_only":
            np.testing.assert_array_equal(q_final[:3], q[:3])


def test_one_step_converges_close_target(wbc):
    position, quaternion = wbc.ee_pose(HOME_Q)
    result = wbc.solve(HOME_Q, (position + [0.01, 0.0, 0.0], quaternion))
    assert result.converged and 0 < result.iterations <= 20
    assert result.position_error_m < 2e-4
    still = wbc.solve(result.q_command, (position + [0.01, 0.0, 0.0], quaternion))
    assert still.iterations == 0 and still.converged
    np.testing.assert_array_equal(still.q_command, result.q_command)


def adversarial_targets(wbc: WholeBodyController, q: np.ndarray) -> list:
    position, quaternion = wbc.ee_pose(q)
    return [
        (position + [5.0, 0.0, 0.0], quaternion),  # far away
        (position + [-3.0, 2.0, 0.0], quaternion),  # behind the robot
        (np.array([position[0], position[1], -1.0]), quaternion),  # below the floor
        (position, quat_multiply(quaternion, FLIP_X)),  # flipped orientation
        (np.array([0.0, 0.0, 3.0]), yaw_to_quat(np.pi)),  # above the robot, turned around
        (np.array([1e3, -1e3, 1e3]), np.array([0.0, 0.0, 0.0, 1.0])),  # absurdly far
    ]


@pytest.mark.parametrize("mode", ["whole_body", "arm_only"])
def test_limits_hold_on_random_and_adversarial_targets(wbc, mode):
    rng = np.random.default_rng(3)
    # Starts on the joint limits (limited arm joints at their upper / lower bounds) and random ones.
    at_upper = np.where(np.isfinite(wbc.upper), wbc.upper, RETRACT_Q)
    at_lower = np.where(np.isfinite(wbc.lower), wbc.lower, RETRACT_Q)
    starts = [at_upper, at_lower] + [random_start(wbc, rng) for _ in range(3)]
    for q in starts:
        for target in adversarial_targets(wbc, q) + [reachable_target(wbc, q, rng, 1.0)]:
            q_now = q.copy()
            for _ in range(4):
                result = wbc.solve(q_now, target, mode=mode)
                assert_step_within_limits(wbc, q_now, result.q_command)
                if mode == "arm_only":
                    np.testing.assert_array_equal(result.q_command[:3], q[:3])
                q_now = result.q_command
    far = wbc.solve(HOME_Q, adversarial_targets(wbc, HOME_Q)[0])
    assert not far.converged and far.iterations == 20 and far.position_error_m > 4.0


def test_velocity_limit_is_used_toward_far_target(wbc):
    """Far targets get the best reachable motion: some joint moves at its limit."""
    position, quaternion = wbc.ee_pose(HOME_Q)
    result = wbc.solve(HOME_Q, (position + [2.0, 0.0, 0.0], quaternion))
    step = np.abs(result.q_command - HOME_Q) / (wbc.velocity_limit * wbc.dt)
    assert step.max() == pytest.approx(1.0, abs=1e-9)
    before, _ = wbc.ee_pose(HOME_Q)
    after, _ = wbc.ee_pose(result.q_command)
    assert after[0] - before[0] > 0.02  # it moved toward the target


def test_input_outside_limits_moves_back(wbc):
    q = HOME_Q.copy()
    q[4] = wbc.upper[4] + 0.05  # joint_2 beyond its range (soft limits in simulation)
    position, quaternion = wbc.ee_pose(HOME_Q)
    result = wbc.solve(q, (position + [0.3, 0.0, 0.0], quaternion))
    assert result.q_command[4] < q[4]
    assert abs(result.q_command[4] - q[4]) <= wbc.velocity_limit[4] * wbc.dt + 1e-12
    q[4] = wbc.upper[4] + 0.005
    assert wbc.solve(q, (position, quaternion)).q_command[4] <= wbc.upper[4]


def test_stateless_and_reusable(wbc):
    rng = np.random.default_rng(4)
    q, target = random_start(wbc, rng), None
    target = reachable_target(wbc, q, rng, 0.3)
    first = wbc.solve(q, target)
    for _ in range(3):
        other = random_start(wbc, rng)
        wbc.solve(other, reachable_target(wbc, other, rng, 0.3), mode="arm_only")
    again = wbc.solve(q, target)
    np.testing.assert_array_equal(first.q_command, again.q_command)
    assert first.iterations == again.iterations


def test_target_formats_agree(wbc):
    position, quaternion = wbc.ee_pose(HOME_Q)
    position = position + [0.05, -0.03, 0.02]
    as_tuple = wbc.solve(HOME_Q, (position, quaternion)).q_command
    as_array = wbc.solve(HOME_Q, np.concatenate([position, quaternion])).q_command
    as_matrix = wbc.solve(HOME_Q, pose_to_matrix(position, quaternion)).q_command
    unnormalised = wbc.solve(HOME_Q, (position, 3.0 * quaternion)).q_command
    np.testing.assert_allclose(as_array, as_tuple, atol=1e-12)
    np.testing.assert_allclose(as_matrix, as_tuple, atol=1e-9)
    np.testing.assert_allclose(unnormalised, as_tuple, atol=1e-12)


@pytest.mark.parametrize(
    "q, target, mode, message",
    [
        (HOME_Q, "ok", "flying", "mode"),
        (HOME_Q, "ok", None, "mode"),
        (HOME_Q[:9], "ok", "whole_body", "10 values"),
        (np.r_[HOME_Q[:9], np.nan], "ok", "whole_body", "non-finite"),
        (np.r_[HOME_Q[:9], np.inf], "ok", "whole_body", "non-finite"),
        (HOME_Q, (np.zeros(3), np.zeros(4)), "whole_body", "zero norm"),
        (HOME_Q, (np.zeros(3), np.array([1.0, np.nan, 0.0, 0.0])), "whole_body", "non-finite"),
        (HOME_Q, (np.array([np.nan, 0.0, 0.0]), np.array([1.0, 0, 0, 0])), "whole_body", "non-finite"),
        (HOME_Q, (np.zeros(2), np.array([1.0, 0, 0, 0])), "whole_body", "3 values"),
        (HOME_Q, (np.zeros(3), np.array([1.0, 0, 0])), "whole_body", "4 values"),
        (HOME_Q, np.zeros(6), "whole_body", "shape"),
        (HOME_Q, np.diag([2.0, 1.0, 1.0, 1.0]), "whole_body", "not a rotation"),
        (HOME_Q, np.r_[np.eye(4)[:3], [[1.0, 0, 0, 1]]], "whole_body", "last row"),
    ],
)
def test_invalid_inputs_raise_value_error(wbc, q, target, mode, message):
    if isinstance(target, str):
        target = wbc.ee_pose(HOME_Q)
    with pytest.raises(ValueError, match=message):
        wbc.solve(q, target, mode=mode)


def test_config_validation(model):
    with pytest.raises(ValueError, match="solver"):
        WbcConfig(solver="cvxpy")
    with pytest.raises(ValueError, match="max_iterations"):
        WbcConfig(max_iterations=0)
    with pytest.raises(ValueError, match="dt"):
        WbcConfig(dt=-0.1)
    with pytest.raises(ValueError, match="no geom"):
        WholeBodyController(model, WbcConfig(collision_avoidance=True, arm_collision_geoms=("nope",)))
    import qpsolvers

    for name in ("quadprog", "osqp"):
        if name in qpsolvers.available_solvers:
            WholeBodyController(model, WbcConfig(solver=name))
        else:
            with pytest.raises(ValueError, match="not installed"):
                WholeBodyController(model, WbcConfig(solver=name))


# Equivalence with mink ----------------------------------------------------------------------


def test_frame_error_matches_mink_frame_task(model):
    rng = np.random.default_rng(5)
    configuration = mink.Configuration(model)
    task = mink.FrameTask("pinch_site", "site", position_cost=1.0, orientation_cost=1.0)
    kernels = [_numpy_error_and_jlog] + ([_native_error_and_jlog] if mink.tasks.frame_task._native is not None else [])
    for _ in range(20):
        q = model.qpos0.copy()
        q[:10] = RETRACT_Q + rng.normal(0.0, 0.8, 10)
        configuration.update(q)
        target = mink.SE3.sample_uniform()
        task.set_target(target)
        site = configuration.data.site("pinch_site")
        body_jacobian = configuration.get_frame_jacobian("pinch_site", "site")
        for kernel in kernels:
            error, jlog = kernel(target.wxyz_xyz, site.xmat, site.xpos)
            np.testing.assert_allclose(error, task.compute_error(configuration), atol=1e-10)
            np.testing.assert_allclose(-jlog @ body_jacobian, task.compute_jacobian(configuration), atol=1e-10)


@pytest.mark.parametrize("mode", ["whole_body", "arm_only"])
def test_single_qp_step_matches_mink_solve_ik(model, mode):
    """One sub-step from the same state: the controller's QP solution is mink.solve_ik's."""
    config = WbcConfig(dt=WbcConfig().substep_dt, max_iterations=1)
    fast, reference = WholeBodyController(model, config), MinkReferenceLoop(model, config)
    rng = np.random.default_rng(6)
    for _ in range(15):
        q = random_start(fast, rng)
        target = (rng.uniform([-0.5, -0.5, 0.2], [1.5, 0.5, 1.4]), mink.SO3.sample_uniform().wxyz)
        a, b = fast.solve(q, target, mode), reference.solve(q, target, mode)
        assert a.iterations == b.iterations == 1
        np.testing.assert_allclose(a.q_command, b.q_command, atol=1e-12)


@pytest.mark.parametrize("solver, tolerance", [("daqp", 1e-6), ("clarabel", 1e-5)])
def test_full_solve_matches_mink_reference_loop(model, solver, tolerance):
    config = WbcConfig(solver=solver)
    fast, reference = WholeBodyController(model, config), MinkReferenceLoop(model, config)
    rng = np.random.default_rng(7)
    for index in range(10 if solver == "daqp" else 4):
        mode = "arm_only" if index % 3 == 2 else "whole_body"
        q = random_start(fast, rng)
        target = reachable_target(fast, q, rng, 0.3, arm_only=mode == "arm_only")
        a, b = fast.solve(q, target, mode), reference.solve(q, target, mode)
        assert a.iterations == b.iterations and a.converged == b.converged
        np.testing.assert_allclose(a.q_command, b.q_command, atol=tolerance)
        assert a.position_error_m == pytest.approx(b.position_error_m, abs=1e-7)


# Collision avoidance -----------------------------------------------------------------------


def min_pair_distance(model: mujoco.MjModel, pairs, q: np.ndarray) -> float:
    data = mujoco.MjData(model)
    data.qpos[:10] = q
    mujoco.mj_kinematics(model, data)
    fromto = np.zeros(6)
    return min(mujoco.mj_geomDistance(model, data, a, b, 10.0, fromto) for a, b in pairs)


def test_collision_pairs_and_rows_match_mink(model, wbc_collision):
    config = wbc_collision.config
    arm_ids, base_ids = collision_geom_groups(model, config)
    names = {model.geom(g).name for g in arm_ids} | {model.geom(g).name for g in base_ids}
    assert {"gripper_palm", "finger_left_pad", "link_7", "base_body", "base1_mount", "base2_mount"} <= names
    reference = MinkReferenceLoop(model, config)
    pairs = collision_pairs(model, arm_ids, base_ids)
    assert sorted(reference.collision_limit.geom_id_pairs) == pairs
    rows = CollisionRows(model, pairs, np.array([model.joint(n).id for n in CONTROLLED_JOINTS]), config)
    rng = np.random.default_rng(8)
    active_rows = 0
    for _ in range(40):  # arm configurations folded toward the base, many pairs in range
        q = HOME_Q + rng.normal(0.0, 0.6, 10)
        q_full = reference.model.qpos0.copy()
        q_full[:10] = q
        reference.configuration.update(q_full)
        G_mink, h_mink = reference.collision_limit.compute_qp_inequalities(reference.configuration, config.substep_dt)
        data = reference.configuration.data
        rows.start(data)
        ours = rows.rows(data, slice(0, model.nv))
        active = np.isfinite(h_mink)
        if ours is None:
            assert not active.any()
            continue
        G, h = ours
        order_mink, order_ours = np.lexsort(G_mink[active].T), np.lexsort(G.T)
        np.testing.assert_allclose(G[order_ours], G_mink[active][order_mink], atol=1e-12)
        np.testing.assert_allclose(h[order_ours], h_mink[active][order_mink], atol=1e-12)
        active_rows += len(h)
    assert active_rows > 20


def test_pair_motion_bounds_are_conservative(model):
    config = WbcConfig(collision_avoidance=True)
    arm_ids, base_ids = collision_geom_groups(model, config)
    pairs = collision_pairs(model, arm_ids, base_ids)
    joint_ids = np.array([model.joint(n).id for n in CONTROLLED_JOINTS])
    bounds = pair_motion_bounds(model, pairs, joint_ids)
    assert np.all(bounds[:, :3] == 0.0)  # the base moves both groups together
    rng = np.random.default_rng(9)
    data = mujoco.MjData(model)
    fromto = np.zeros(6)
    for _ in range(30):
        q = HOME_Q + rng.normal(0.0, 0.8, 10)
        dq = rng.normal(0.0, 0.05, 10)
        distances = []
        for q_at in (q, q + dq):
            data.qpos[:10] = q_at
            mujoco.mj_kinematics(model, data)
            distances.append([mujoco.mj_geomDistance(model, data, a, b, 10.0, fromto) for a, b in pairs])
        change = np.abs(np.subtract(*distances))
        assert np.all(change <= bounds @ np.abs(dq) + 1e-9)


@pytest.mark.parametrize("goal", ["base1_mount", "base2_mount", "base_body"])
def test_collision_avoidance_keeps_two_centimetres(model, wbc, wbc_collision, goal):
    """Drive the pinch point into a camera mount / the base top, arm only and whole body; the
    listed pairs stay >= 2 cm apart with collision avoidance and come closer without it."""
    pairs = wbc_collision._collision.pairs
    data = mujoco.MjData(model)
    data.qpos[:10] = HOME_Q
    mujoco.mj_kinematics(model, data)
    goal_position = data.geom(goal).xpos.copy()
    for mode in ("arm_only", "whole_body"):
        closest = {}
        for name, controller in (("with", wbc_collision), ("without", wbc)):
            q, closest[name] = HOME_Q.copy(), np.inf
            for _ in range(30):
                _, quaternion = controller.ee_pose(q)
                result = controller.solve(q, (goal_position, quaternion), mode=mode)
                assert_step_within_limits(controller, q, result.q_command)
                q = result.q_command
                closest[name] = min(closest[name], min_pair_distance(model, pairs, q))
        # measured here with another distmax than the controller's: equal up to MuJoCo's ccd_tolerance (1e-6)
        assert closest["with"] >= config_min_distance(wbc_collision) - 1e-6, (goal, mode, closest)
        assert closest["without"] < 0.0, (goal, mode, closest)


def config_min_distance(controller: WholeBodyController) -> float:
    return controller.config.collision_min_distance_m


def test_collision_solve_matches_reference_without_halvings(model, wbc_collision):
    reference = MinkReferenceLoop(model, wbc_collision.config)
    rng = np.random.default_rng(10)
    compared = 0
    for _ in range(12):
        q = random_start(wbc_collision, rng)
        target = reachable_target(wbc_collision, q, rng, 0.3)
        a, b = wbc_collision.solve(q, target), reference.solve(q, target)
        if a.collision_halvings:
            continue
        compared += 1
        # Most solves agree to 1e-13; where a collision constraint sits at its bound the QP's answer
        # is only as exact as the solver's tolerance (1.2e-6 rad seen with daqp 0.11 / mink 1.3).
        np.testing.assert_allclose(a.q_command, b.q_command, atol=1e-5)
    assert compared >= 8


def test_target_parsing_layout():
    wxyz_xyz = target_to_wxyz_xyz(np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 2.0]))
    np.testing.assert_allclose(wxyz_xyz, [0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0])
