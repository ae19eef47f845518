"""The whole-body controller, unchanged, on the published TidyBot++ MJCF (``../shared/models/
stanford_tidybot``, mesh geoms without names, gripper equality constraints): joints and site found
by name, targets reached, limits kept, mink's loop matched, collision margin kept."""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np
import pytest

from homer_wbc.config import WbcConfig
from homer_wbc.controller import WholeBodyController
from homer_wbc.limits import collision_geom_groups
from homer_wbc.reference import MinkReferenceLoop
from homer_wbc.robot_model import CONTROLLED_JOINTS, HOME_Q

MODEL_XML = (
    pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "models" / "stanford_tidybot" / "tidybot.xml"
)

pytestmark = pytest.mark.skipif(not MODEL_XML.is_file(), reason=f"published model not found at {MODEL_XML}")


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(MODEL_XML))


@pytest.fixture(scope="module")
def wbc(model) -> WholeBodyController:
    return WholeBodyController(model)


def random_problem(wbc: WholeBodyController, rng: np.random.Generator, scale: float, arm_only: bool = False):
    q = wbc.retract_q + rng.normal(0.0, 0.3, 10)
    q[:3] = rng.uniform([-1.0, -1.0, -np.pi], [1.0, 1.0, np.pi])
    q = np.clip(q, wbc.lower + 0.02, wbc.upper - 0.02)
    q_goal = q + rng.uniform(-scale, scale, 10)
    if arm_only:
        q_goal[:3] = q[:3]
    return q, wbc.ee_pose(np.clip(q_goal, wbc.lower + 0.02, wbc.upper - 0.02))


def test_joints_found_by_name(model, wbc):
    assert model.nq > 10  # the published model has gripper joints besides the controlled ones
    for index, name in enumerate(CONTROLLED_JOINTS):
        joint = model.joint(name)
        expected_lower = joint.range[0] if model.jnt_limited[joint.id] else -np.inf
        assert wbc.lower[index] == expected_lower


@pytest.mark.parametrize("mode", ["whole_body", "arm_only"])
def test_reaches_targets_within_limits(wbc, mode):
    rng = np.random.default_rng(11)
    for _ in range(4):
        q, target = random_problem(wbc, rng, 0.4, arm_only=mode == "arm_only")
        for _ in range(25):
            result = wbc.solve(q, target, mode=mode)
            assert np.all(result.q_command >= wbc.lower) and np.all(result.q_command <= wbc.upper)
            assert np.all(np.abs(result.q_command - q) <= wbc.velocity_limit * wbc.dt + 1e-12)
            if mode == "arm_only":
                np.testing.assert_array_equal(result.q_command[:3], q[:3])
            q = result.q_command
        assert result.position_error_m < 1e-3 and result.orientation_error_rad < 1e-2


def test_matches_mink_reference_loop(model, wbc):
    reference = MinkReferenceLoop(model, wbc.config)
    rng = np.random.default_rng(12)
    for index in range(8):
        mode = "arm_only" if index % 2 else "whole_body"
        q, target = random_problem(wbc, rng, 0.3, arm_only=mode == "arm_only")
        a, b = wbc.solve(q, target, mode), reference.solve(q, target, mode)
        assert a.iterations == b.iterations
        np.testing.assert_allclose(a.q_command, b.q_command, atol=1e-6)


def test_collision_margin_on_mesh_geoms(model):
    """Unnamed mesh geoms: the arm subtree against the base weld (base plates, arm mount)."""
    config = WbcConfig(collision_avoidance=True)
    arm_ids, base_ids = collision_geom_groups(model, config)
    base_body = model.body("base_link").id
    assert all(model.body_weldid[model.geom_bodyid[g]] == base_body for g in base_ids)
    assert len(arm_ids) > 10 and len(base_ids) >= 5
    controller = WholeBodyController(model, config)
    pairs = controller._collision.pairs
    data = mujoco.MjData(model)
    fromto = np.zeros(6)

    def closest(q: np.ndarray) -> float:
        data.qpos[:10] = q
        mujoco.mj_kinematics(model, data)
        return min(mujoco.mj_geomDistance(model, data, a, b, 10.0, fromto) for a, b in pairs)

    goal = np.array([-0.15, 0.0, 0.30])  # on the base top, behind the arm
    q = HOME_Q.copy()
    start = closest(q)
    lowest = start
    for _ in range(25):
        _, quaternion = controller.ee_pose(q)
        q = controller.solve(q, (goal, quaternion), mode="arm_only").q_command
        lowest = min(lowest, closest(q))
    assert lowest >= min(start, config.collision_min_distance_m)
    position, _ = controller.ee_pose(q)
    assert np.linalg.norm(position - goal) > 0.02  # it was stopped short of the goal
