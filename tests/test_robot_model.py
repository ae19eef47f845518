"""The project's TidyBot++ model: structure, kinematics against the published model, grasping."""

from __future__ import annotations

import os
import pathlib

os.environ.setdefault("MUJOCO_GL", "egl")

import mink
import mujoco
import numpy as np
import pytest

from homer_wbc import robot_model as rm

REFERENCE_XML = (
    pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "models" / "stanford_tidybot" / "tidybot.xml"
)


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return rm.load_robot_model()


def test_structure(model: mujoco.MjModel) -> None:
    names = [model.joint(i).name for i in range(model.njnt)]
    assert tuple(names[:10]) == rm.CONTROLLED_JOINTS
    assert model.joint("joint_x").type == mujoco.mjtJoint.mjJNT_SLIDE
    assert np.allclose(model.joint("joint_x").axis, [1, 0, 0]) and np.allclose(model.joint("joint_y").axis, [0, 1, 0])
    assert model.joint("joint_th").type == mujoco.mjtJoint.mjJNT_HINGE
    for cam in rm.CAMERAS:
        assert model.camera(cam).id >= 0
    assert model.site(rm.EE_SITE).id >= 0
    for geom in rm.ARM_COLLISION_GEOMS + rm.BASE_COLLISION_GEOMS:
        assert model.geom(geom).id >= 0
    assert [model.actuator(i).name for i in range(model.nu)] == list(rm.CONTROLLED_JOINTS) + [rm.GRIPPER_ACTUATOR]
    # Gen3 limits: joints 2, 4, 6 are limited, the others continuous.
    for joint in ("joint_2", "joint_4", "joint_6"):
        assert model.jnt_limited[model.joint(joint).id]
    for joint in ("joint_1", "joint_3", "joint_5", "joint_7"):
        assert not model.jnt_limited[model.joint(joint).id]
    assert model.opt.timestep == pytest.approx(0.002)


def test_base_cameras_look_forward_and_down(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("retract").id)
    mujoco.mj_forward(model, data)
    for cam in ("base1", "base2"):
        forward = -data.cam(cam).xmat.reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
        assert forward[0] > 0.5 and forward[2] < -0.2, (cam, forward)


@pytest.mark.skipif(not REFERENCE_XML.exists(), reason="published TidyBot++ model (../shared) not present")
def test_pinch_site_matches_published_model(model: mujoco.MjModel) -> None:
    reference = mujoco.MjModel.from_xml_path(str(REFERENCE_XML))
    data, ref_data = mujoco.MjData(model), mujoco.MjData(reference)
    idx, ref_idx = rm.controlled_qpos_indices(model), rm.controlled_qpos_indices(reference)
    rng = np.random.default_rng(0)
    for _ in range(300):
        q = np.concatenate([rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi, 8)])
        data.qpos[idx] = q
        ref_data.qpos[ref_idx] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_kinematics(reference, ref_data)
        ours, theirs = data.site(rm.EE_SITE), ref_data.site(rm.EE_SITE)
        assert np.linalg.norm(ours.xpos - theirs.xpos) < 0.01
        rel = ours.xmat.reshape(3, 3).T @ theirs.xmat.reshape(3, 3)
        assert np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1)) < 0.01
    for joint in ("joint_2", "joint_4", "joint_6"):
        assert np.allclose(model.joint(joint).range, reference.joint(joint).range, atol=0.02)


def _scene_with_cube(position: tuple[float, float, float]) -> mujoco.MjModel:
    spec = rm.build_robot_spec(keyframes=False)
    body = spec.worldbody.add_body(name="cube", pos=list(position))
    body.add_freejoint()
    body.add_geom(name="cube", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02] * 3, density=5000, rgba=[0, 0.8, 0, 1])
    return spec.compile()


def test_gripper_grasps_and_lifts_a_4cm_cube() -> None:
    """Physics: position actuators track IK waypoints; the fingers hold a 0.32 kg cube while lifting."""
    model = _scene_with_cube((0.7, 0.05, 0.02))
    data = mujoco.MjData(model)
    idx, act = rm.controlled_qpos_indices(model), rm.controlled_actuator_indices(model)
    data.qpos[idx] = rm.RETRACT_Q
    data.ctrl[act] = rm.RETRACT_Q
    mujoco.mj_forward(model, data)
    configuration = mink.Configuration(model)
    task = mink.FrameTask(rm.EE_SITE, "site", position_cost=1.0, orientation_cost=1.0)
    limits = [mink.ConfigurationLimit(model)]
    gripper_down = mink.SO3.from_matrix(np.diag([1.0, -1.0, -1.0]))
    grip_id = model.actuator(rm.GRIPPER_ACTUATOR).id

    def move(position: list[float], grip: float, steps: int) -> None:
        for _ in range(steps):
            q = data.qpos.copy()
            q[idx] = data.ctrl[act]
            configuration.update(q)
            task.set_target(mink.SE3.from_rotation_and_translation(gripper_down, np.array(position)))
            for _ in range(10):
                configuration.integrate_inplace(
                    mink.solve_ik(configuration, [task], 0.01, "daqp", damping=1.0, limits=limits), 0.01
                )
            data.ctrl[act] = configuration.q[idx]
            data.ctrl[grip_id] = grip
            for _ in range(50):
                mujoco.mj_step(model, data)

    move([0.7, 0.05, 0.15], 0.0, 30)
    move([0.7, 0.05, 0.025], 0.0, 15)
    assert rm.gripper_opening(model, data) < 0.05
    move([0.7, 0.05, 0.025], 1.0, 10)
    assert 0.4 < rm.gripper_opening(model, data) < 0.7  # stopped by the 4 cm cube, not fully closed
    move([0.7, 0.05, 0.3], 1.0, 30)
    assert data.body("cube").xpos[2] > 0.25
    move([0.7, 0.05, 0.3], 0.0, 15)  # releasing drops it
    assert data.body("cube").xpos[2] < 0.05
