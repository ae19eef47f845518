"""Keypose interpolation: bounded straight-line steps with slerp, converging to the keypose."""

import numpy as np
import pytest
from homer_client.geometry import quat_angle_between, quat_from_axis_angle, yaw_to_quat

from homer_wbc.interpolation import MAX_STEP_M, interpolation_step, keypose_reached


def test_steps_are_bounded_straight_and_converge() -> None:
    start = np.concatenate([[0.1, 0.0, 0.5], yaw_to_quat(0.0)])
    goal = np.concatenate([[0.9, 0.3, 0.1], quat_from_axis_angle([1, 0, 0], np.pi)])
    pose = start.copy()
    direction = (goal[:3] - start[:3]) / np.linalg.norm(goal[:3] - start[:3])
    for step in range(30):
        nxt = interpolation_step(pose, goal)
        move = nxt[:3] - pose[:3]
        assert np.linalg.norm(move) <= MAX_STEP_M + 1e-12
        # every step stays on the straight line from the start
        offset = nxt[:3] - start[:3]
        assert np.linalg.norm(offset - np.dot(offset, direction) * direction) < 1e-9
        pose = nxt
        if keypose_reached(pose, goal):
            break
    assert keypose_reached(pose, goal)
    assert step == int(np.ceil(np.linalg.norm(goal[:3] - start[:3]) / MAX_STEP_M)) - 1
    assert quat_angle_between(pose[3:], goal[3:]) < 1e-6


def test_pure_rotation_progresses_and_bad_shapes_fail() -> None:
    start = np.concatenate([[0.5, 0.0, 0.3], yaw_to_quat(0.0)])
    goal = np.concatenate([[0.5, 0.0, 0.3], yaw_to_quat(np.pi / 2)])
    nxt = interpolation_step(start, goal)
    assert 0 < quat_angle_between(start[3:], nxt[3:]) < np.pi / 2
    assert not keypose_reached(start, goal)
    with pytest.raises(ValueError):
        interpolation_step(start[:3], goal)
