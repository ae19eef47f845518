"""TidyBot++'s phone mapping and the message parser, against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from homer.clients.teleop.mapping import PhoneMapping, heading_change, robot_pose_from_webxr
from homer.clients.teleop.messages import (
    IdleMessage,
    MessageError,
    PoseMessage,
    StateMessage,
    parse_message,
)
from homer_client.geometry import quat_angle_between, quat_from_axis_angle, quat_multiply, quat_to_matrix, yaw_to_quat
from scipy.spatial.transform import Rotation

NO_OFFSET = np.zeros(3)
EE_START = np.array([0.5, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0])


def xr_quat(axis_xr, angle_rad: float) -> np.ndarray:
    """A WebXR-axes rotation, w x y z."""
    return quat_from_axis_angle(axis_xr, angle_rad)


def pose(device: str, mode: str, position_xr=(0.0, 0.0, 0.0), quat_xr=(1.0, 0.0, 0.0, 0.0), gripper=0.0, t=0.0):
    return PoseMessage(t, device, mode, np.asarray(position_xr, float), np.asarray(quat_xr, float), gripper)


def touch(mapping: PhoneMapping, device: str, mode: str, **kwargs) -> None:
    """The three messages of a touch-down at one pose (the first two are skipped)."""
    for _ in range(3):
        mapping.process(pose(device, mode, **kwargs))


def fresh(camera_offset_m=NO_OFFSET, base=(0.0, 0.0, 0.0)) -> PhoneMapping:
    mapping = PhoneMapping(camera_offset_m)
    mapping.reset(EE_START, np.array(base, float), 0.0)
    return mapping


# Axes ------------------------------------------------------------------------------------------------


def test_webxr_axes_become_robot_axes() -> None:
    # WebXR +x right, +y up, +z back -> robot +x forward, +y left, +z up: (x, y, z)_robot = (-z, -x, y)
    position, quat = robot_pose_from_webxr(np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0, 0]), NO_OFFSET)
    np.testing.assert_allclose(position, [-3.0, -1.0, 2.0])
    np.testing.assert_allclose(quat, [1.0, 0, 0, 0])
    # turning about WebXR's up (+y) is turning about the robot's up (+z); about WebXR +x (right) is about
    # robot -y; about WebXR +z (back) is about robot -x
    for axis_xr, axis_robot in (([0, 1, 0], [0, 0, 1]), ([1, 0, 0], [0, -1, 0]), ([0, 0, 1], [-1, 0, 0])):
        _, quat = robot_pose_from_webxr(np.zeros(3), xr_quat(axis_xr, 0.3), NO_OFFSET)
        assert quat_angle_between(quat, quat_from_axis_angle(axis_robot, 0.3)) < 1e-6


def test_the_pose_moves_from_the_camera_to_the_phone_centre() -> None:
    offset = np.array([0.0, 0.02, -0.04])
    position, _ = robot_pose_from_webxr(np.zeros(3), np.array([1.0, 0, 0, 0]), offset)
    np.testing.assert_allclose(position, offset)
    # yawed 90 degrees left: the offset's +y (left) points backward (-x)
    position, _ = robot_pose_from_webxr(np.zeros(3), xr_quat([0, 1, 0], math.pi / 2), offset)
    np.testing.assert_allclose(position, [-0.02, 0.0, -0.04], atol=1e-12)


def test_matches_tidybots_convert_webxr_pose() -> None:
    rng = np.random.default_rng(0)
    offset = np.array([0.0, 0.02, -0.04])
    for _ in range(5):
        p = rng.normal(size=3)
        q_xyzw = Rotation.random(random_state=rng).as_quat()
        # TidyBot++ (policies.py): pos = [-z, -x, y]; rot = R.from_quat([-qz, -qx, qy, qw]); pos += rot.apply(offset)
        rot = Rotation.from_quat([-q_xyzw[2], -q_xyzw[0], q_xyzw[1], q_xyzw[3]])
        expected = np.array([-p[2], -p[0], p[1]]) + rot.apply(offset)
        position, quat = robot_pose_from_webxr(p, np.array([q_xyzw[3], *q_xyzw[:3]]), offset)
        np.testing.assert_allclose(position, expected, atol=1e-12)
        x, y, z, w = rot.as_quat()
        assert quat_angle_between(quat, [w, x, y, z]) < 1e-6


# Relative motion ---------------------------------------------------------------------------------------


def test_the_first_two_enabled_messages_are_ignored_then_motion_is_relative_to_touch_down() -> None:
    mapping = fresh()
    far = (5.0, 5.0, 5.0)
    mapping.process(pose("phone", "arm", position_xr=far))
    mapping.process(pose("phone", "arm", position_xr=(9.0, 9.0, 9.0)))
    assert mapping.primary is None
    np.testing.assert_allclose(mapping.targets().ee_target_world, EE_START)
    mapping.process(pose("phone", "arm", position_xr=far))  # third: touch-down at `far`
    assert mapping.primary == "phone"
    np.testing.assert_allclose(mapping.targets().ee_target_world, EE_START)
    # 10 cm toward WebXR -z (forward) and 5 cm up
    mapping.process(pose("phone", "arm", position_xr=(5.0, 5.05, 4.9)))
    np.testing.assert_allclose(mapping.targets().ee_target_world, [0.6, 0.0, 0.85, 1, 0, 0, 0], atol=1e-12)
    # lifting the finger and touching again elsewhere keeps the target (a new reference, two skipped)
    mapping.process(IdleMessage(0.0, "phone"))
    assert mapping.primary is None
    mapping.process(pose("phone", "arm", position_xr=(-3.0, 0.0, 0.0)))
    mapping.process(pose("phone", "arm", position_xr=(-3.0, 0.0, 0.0)))
    touch(mapping, "phone", "arm", position_xr=(-3.0, 0.0, 0.0))
    np.testing.assert_allclose(mapping.targets().ee_target_world[:3], [0.6, 0.0, 0.85], atol=1e-12)


def test_turning_the_phone_turns_the_target_about_its_own_position() -> None:
    mapping = fresh(camera_offset_m=np.array([0.0, 0.02, -0.04]))
    touch(mapping, "phone", "arm")
    # the camera moves as the phone turns about its centre: the centre stays, so the position does
    yaw = xr_quat([0, 1, 0], 0.5)
    _, quat_robot = robot_pose_from_webxr(np.zeros(3), yaw, np.zeros(3))
    offset = np.array([0.0, 0.02, -0.04])
    camera_robot = offset - quat_to_matrix(quat_robot) @ offset  # centre stays at `offset`
    camera_xr = np.array([-camera_robot[1], camera_robot[2], -camera_robot[0]])
    mapping.process(pose("phone", "arm", position_xr=camera_xr, quat_xr=yaw, gripper=0.4))
    target = mapping.targets()
    np.testing.assert_allclose(target.ee_target_world[:3], EE_START[:3], atol=1e-12)
    assert quat_angle_between(target.ee_target_world[3:], yaw_to_quat(0.5)) < 1e-6
    assert target.gripper == pytest.approx(0.4)


def test_the_gripper_is_the_touch_down_value_plus_the_swipe_clipped() -> None:
    mapping = fresh()
    touch(mapping, "phone", "arm", gripper=0.0)
    mapping.process(pose("phone", "arm", gripper=1.0))
    assert mapping.targets().gripper == 1.0
    mapping.process(IdleMessage(0.0, "phone"))
    touch(mapping, "phone", "arm", gripper=0.0)
    mapping.process(pose("phone", "arm", gripper=0.7))
    assert mapping.targets().gripper == 1.0  # clipped
    mapping.process(pose("phone", "arm", gripper=-0.25))
    assert mapping.targets().gripper == pytest.approx(0.75)


def test_the_base_frame_target_is_compensated_while_the_base_turns() -> None:
    mapping = fresh()
    touch(mapping, "phone", "arm")
    mapping.process(pose("phone", "arm", position_xr=(0.0, 0.0, -0.1)))  # world target (0.6, 0, 0.8)
    np.testing.assert_allclose(mapping.ee_target_base(np.zeros(3))[:3], [0.6, 0.0, 0.8], atol=1e-12)
    # the base turns 90 degrees left: in its frame the world-fixed target is now to the right
    turned = mapping.ee_target_base(np.array([0.0, 0.0, math.pi / 2]))
    np.testing.assert_allclose(turned[:3], [0.0, -0.6, 0.8], atol=1e-12)
    assert quat_angle_between(turned[3:], yaw_to_quat(-math.pi / 2)) < 1e-6
    # TidyBot++'s formula (no mount offset): a = a_ref + Rz(th)^-1 (dp + Rz(th_ref) a_ref - Rz(th) a_ref + b_ref - b)
    a_ref, dp, th = np.array([0.5, 0.0, 0.8]), np.array([0.1, 0.0, 0.0]), math.pi / 2
    z_rot = Rotation.from_rotvec([0, 0, th])
    tidybot = a_ref + z_rot.inv().apply(dp + a_ref - z_rot.apply(a_ref))
    np.testing.assert_allclose(turned[:3], tidybot, atol=1e-12)


def test_base_mode_moves_the_base_target_and_carries_the_arm() -> None:
    mapping = fresh(base=(1.0, 2.0, 0.0))
    touch(mapping, "phone", "base")
    turn = xr_quat([0, 1, 0], math.pi / 4)
    mapping.process(pose("phone", "base", position_xr=(-0.1, 0.0, -0.2), quat_xr=turn))
    target = mapping.targets()
    assert target.base_driven and target.enabled
    np.testing.assert_allclose(target.base_target_world, [1.2, 2.1, math.pi / 4], atol=1e-12)
    # the arm's target stays where it was in the base's frame: world (0.5, 0, 0.8) is base (-0.5, -2, 0.8)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    expected = np.array([1.2, 2.1]) + np.array([[c, -s], [s, c]]) @ np.array([-0.5, -2.0])
    np.testing.assert_allclose(target.ee_target_world[:2], expected, atol=1e-12)
    assert quat_angle_between(target.ee_target_world[3:], yaw_to_quat(math.pi / 4)) < 1e-6
    assert heading_change(yaw_to_quat(3.0)) == pytest.approx(3.0)


def test_a_second_device_drives_only_the_base() -> None:
    mapping = fresh()
    touch(mapping, "phone-a", "arm")
    touch(mapping, "phone-b", "arm")  # asks for the arm
    assert (mapping.primary, mapping.secondary) == ("phone-a", "phone-b")
    mapping.process(pose("phone-b", "arm", position_xr=(0.0, 0.0, -0.3)))
    target = mapping.targets()
    np.testing.assert_allclose(target.ee_target_world, EE_START)  # the arm is the primary's
    np.testing.assert_allclose(target.base_target_world, [0.3, 0.0, 0.0], atol=1e-12)
    # a third device moves nothing
    touch(mapping, "phone-c", "base", position_xr=(0.0, 0.0, 0.0))
    mapping.process(pose("phone-c", "base", position_xr=(0.0, 0.0, -1.0)))
    np.testing.assert_allclose(mapping.targets().base_target_world, [0.3, 0.0, 0.0], atol=1e-12)


def test_release_holds_the_targets_and_needs_a_new_touch() -> None:
    mapping = fresh()
    touch(mapping, "phone", "arm")
    mapping.process(pose("phone", "arm", position_xr=(0.0, 0.0, -0.1)))
    mapping.release()
    assert not mapping.targets().enabled
    mapping.process(pose("phone", "arm", position_xr=(0.0, 0.0, -0.5)))  # first enabled again: skipped
    np.testing.assert_allclose(mapping.targets().ee_target_world[:3], [0.6, 0.0, 0.8], atol=1e-12)


def test_orientation_is_the_phone_rotation_applied_in_the_world() -> None:
    mapping = fresh()
    mapping.reset(np.array([0.5, 0, 0.8, *quat_from_axis_angle([0, 1, 0], math.pi / 2)]), np.zeros(3), 0.0)
    touch(mapping, "phone", "arm")
    mapping.process(pose("phone", "arm", quat_xr=xr_quat([0, 1, 0], 0.3)))
    expected = quat_multiply(yaw_to_quat(0.3), quat_from_axis_angle([0, 1, 0], math.pi / 2))
    assert quat_angle_between(mapping.targets().ee_target_world[3:], expected) < 1e-6


# Messages -----------------------------------------------------------------------------------------------


def test_messages_parse_with_the_quaternion_as_w_x_y_z() -> None:
    message = parse_message(
        {
            "timestamp": 1700000000000,
            "device_id": "abc",
            "teleop_mode": "arm",
            "position": {"x": 0.1, "y": 0.2, "z": 0.3},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(0.25), "w": math.cos(0.25)},
            "gripper_delta": -0.5,
        }
    )
    assert isinstance(message, PoseMessage)
    np.testing.assert_allclose(message.quat_xr_wxyz, [math.cos(0.25), 0, 0, math.sin(0.25)])
    np.testing.assert_allclose(message.position_xr, [0.1, 0.2, 0.3])
    assert message.gripper_delta == -0.5
    base = parse_message(
        {"timestamp": 1, "device_id": "abc", "teleop_mode": "base", "position": {"x": 0, "y": 0, "z": 0},
         "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
    )  # fmt: skip
    assert isinstance(base, PoseMessage) and base.gripper_delta == 0.0
    assert parse_message({"timestamp": 5, "device_id": "abc"}) == IdleMessage(5.0, "abc")
    assert parse_message({"timestamp": 5, "state_update": "reset_env"}) == StateMessage(5.0, "reset_env")


GOOD = {
    "timestamp": 1.0,
    "device_id": "abc",
    "teleop_mode": "arm",
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
    "gripper_delta": 0.0,
}


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"timestamp": None}, "timestamp"),
        ({"timestamp": float("nan")}, "timestamp"),
        ({"device_id": 7}, "device_id"),
        ({"teleop_mode": "legs"}, "teleop_mode"),
        ({"position": {"x": 0.0, "y": 0.0}}, "'z'"),
        ({"position": [0, 0, 0]}, "position"),
        ({"orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 2.0}}, "unit quaternion"),
        ({"orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": True}}, "'w'"),
        ({"gripper_delta": 3.0}, "gripper_delta"),
        ({"gripper_delta": "up"}, "gripper_delta"),
        ({"state_update": "dance"}, "state_update"),
    ],
)
def test_malformed_messages_name_what_is_wrong(change: dict, named: str) -> None:
    with pytest.raises(MessageError, match=named):
        parse_message({**GOOD, **change})


def test_a_message_must_be_an_object_with_a_timestamp() -> None:
    with pytest.raises(MessageError, match="JSON object"):
        parse_message([1, 2])
    with pytest.raises(MessageError, match="timestamp"):
        parse_message({"device_id": "abc"})
    missing_gripper = {k: v for k, v in GOOD.items() if k != "gripper_delta"}
    with pytest.raises(MessageError, match="gripper_delta"):
        parse_message(missing_gripper)
