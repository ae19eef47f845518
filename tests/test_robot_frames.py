"""homer_robot.frames: world vs odometry, the arm mount, and joint wrapping between the model and the arm."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
from homer.clients.robot.observe import RobotKinematics
from homer.clients.robot.standin_sim import SimRobot
from homer.services.wbc.cli import load_model

from homer_robot import frames
from homer_wbc.robot_model import ARM_LINKS, ARM_RETRACT_Q, SIM_ARM_MOUNT


def test_a_planar_pose_survives_the_matrix_round_trip() -> None:
    pose = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(frames.matrix_to_planar_pose(frames.planar_pose_to_matrix(pose)), pose, atol=1e-12)


def test_a_non_planar_transform_is_refused() -> None:
    tilted = frames.planar_pose_to_matrix([0, 0, 0])
    tilted[2, 3] = 0.1
    with pytest.raises(ValueError, match="planar"):
        frames.matrix_to_planar_pose(tilted)


def test_world_equals_odometry_when_world_from_odom_is_the_default_identity() -> None:
    pose = np.array([0.4, 0.1, 4.0])  # odometry's heading is continuous: 4 rad stays 4 rad
    np.testing.assert_array_equal(frames.base_pose_world_from_odom(pose), pose)
    np.testing.assert_array_equal(frames.base_pose_odom_from_world(pose), pose)
    np.testing.assert_array_equal(frames.world_from_odom_at_episode_start(), np.eye(4))


def test_world_from_odom_fixed_at_episode_start_puts_the_base_at_the_world_origin() -> None:
    start_odom = np.array([1.0, 2.0, np.pi / 2])
    world_from_odom = frames.world_from_odom_at_episode_start(start_odom)
    np.testing.assert_allclose(frames.base_pose_world_from_odom(start_odom, world_from_odom), [0, 0, 0], atol=1e-12)
    # One metre along odometry's +y (the base's forward at the start) is one metre along world +x.
    ahead = frames.base_pose_world_from_odom([1.0, 3.0, np.pi / 2], world_from_odom)
    np.testing.assert_allclose(ahead, [1.0, 0.0, 0.0], atol=1e-12)


def test_base_poses_round_trip_between_world_and_odometry_with_continuous_heading() -> None:
    world_from_odom = frames.planar_pose_to_matrix([0.5, -0.3, 2.8])
    for pose_odom in ([0.0, 0.0, 0.0], [1.0, -2.0, 3.1], [-0.2, 0.7, 7.0], [0.1, 0.1, -5.5]):
        pose_world = frames.base_pose_world_from_odom(pose_odom, world_from_odom)
        assert pose_world[2] == pytest.approx(pose_odom[2] + 2.8)  # headings add, never wrapped
        np.testing.assert_allclose(frames.base_pose_odom_from_world(pose_world, world_from_odom), pose_odom, atol=1e-9)


def test_the_arm_mount_sits_0_1199_m_ahead_of_and_0_3948_m_above_the_base_centre() -> None:
    np.testing.assert_allclose(frames.base_from_arm_mount()[:3, 3], [0.1199, 0.0, 0.3948])
    np.testing.assert_array_equal(frames.base_from_arm_mount()[:3, :3], np.eye(3))
    # With the base at (1, 2) facing +y, the mount is 0.1199 m further along +y.
    mount = frames.world_from_arm_mount([1.0, 2.0, np.pi / 2])
    np.testing.assert_allclose(mount[:3, 3], [1.0, 2.1199, 0.3948], atol=1e-12)


def test_the_models_of_the_robot_path_mount_the_arm_where_tidybot_does_and_the_simulator_keeps_its_own() -> None:
    """The controller of ``homer wbc serve --robot tidybot``, the laptop's kinematics and the stand-in
    robot all put ``arm_base`` at ``base_from_arm_mount``; the simulator's model at the base centre."""
    stand_in = SimRobot("cube", seed=0)
    try:
        models = {
            "wbc --robot tidybot": load_model("project", "tidybot"),
            "homer run": RobotKinematics().model,
            "stand-in": stand_in.model,
        }
        for name, model in models.items():
            data = mujoco.MjData(model)
            mujoco.mj_kinematics(model, data)  # the base at the origin: world = base_link
            np.testing.assert_allclose(data.body("arm_base").xpos, frames.base_from_arm_mount()[:3, 3], err_msg=name)
    finally:
        stand_in.close()
    sim = load_model("project", "sim")
    data = mujoco.MjData(sim)
    mujoco.mj_kinematics(sim, data)
    np.testing.assert_allclose(data.body("arm_base").xpos, [0.0, 0.0, SIM_ARM_MOUNT.height_m])


def test_wrap_to_pi_lands_in_the_half_open_interval() -> None:
    wrapped = frames.wrap_to_pi([np.pi, -np.pi, 3 * np.pi, 7.0, -7.0, 0.0])
    assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
    np.testing.assert_allclose(wrapped[:2], [-np.pi, -np.pi])
    np.testing.assert_allclose(np.cos(wrapped), np.cos([np.pi, -np.pi, 3 * np.pi, 7.0, -7.0, 0.0]), atol=1e-12)


def test_the_continuous_joints_are_1_3_5_7_as_in_the_robot_model() -> None:
    assert frames.ARM_JOINT_CONTINUOUS == (True, False, True, False, True, False, True)
    assert all(link.limit_rad < np.pi for link in ARM_LINKS if link.limit_rad is not None)


def test_arm_joints_take_the_2pi_equivalent_nearest_the_model_for_continuous_joints() -> None:
    model_q = np.array([6.0, 0.2, 3.14159265, -2.5, -6.5, 1.0, 12.0])
    q_arm = frames.wrap_to_pi(model_q + np.array([0.05, 0.0, -0.05, 0.0, 0.1, 0.0, -0.2]))
    q_model = frames.arm_q_to_model(q_arm, model_q)
    np.testing.assert_allclose(q_model, model_q + [0.05, 0.0, -0.05, 0.0, 0.1, 0.0, -0.2], atol=1e-9)


def test_limited_joints_keep_their_one_value_inside_the_range_whatever_the_reference() -> None:
    q_arm = np.array([0.0, -2.2, 0.0, 2.5, 0.0, -2.0, 0.0])
    reference = np.array([0.0, 2.0, 0.0, -2.4, 0.0, 1.9, 0.0])  # far away, across +-pi
    np.testing.assert_allclose(frames.arm_q_to_model(q_arm, reference)[[1, 3, 5]], [-2.2, 2.5, -2.0])


def test_model_joints_become_arm_commands_in_0_to_2pi_and_come_back_unchanged() -> None:
    q_model = np.array([-0.1, -0.34906585, 3.14159265, -2.54818071, 7.0, -0.87266463, -1e-17])
    command = frames.model_q_to_arm_command(q_model)
    assert np.all(command >= 0.0) and np.all(command < 2 * np.pi)
    np.testing.assert_allclose(frames.arm_q_to_model(command, q_model), q_model, atol=1e-9)
    np.testing.assert_allclose(frames.model_q_to_arm_command(ARM_RETRACT_Q) % (2 * np.pi), ARM_RETRACT_Q % (2 * np.pi))


def test_wrong_sizes_are_refused_with_the_name() -> None:
    with pytest.raises(ValueError, match="q_arm"):
        frames.arm_q_to_model(np.zeros(6), np.zeros(7))
    with pytest.raises(ValueError, match="base_pose_odom"):
        frames.base_pose_world_from_odom([0.0, 1.0])
