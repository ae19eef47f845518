"""``grasp_offset_target_m`` in ``results.json``: where the gripper was, in the target's frame,
when the agent first commanded it closed (a real simulated episode)."""

from __future__ import annotations

import os
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from homer.clients.evaluation.episode import grasp_offset, run_episode
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer_client.vocabulary import ObsKey

PHYSICS_ONLY = EnvConfig(render=False)


class HoldThenClose:
    """A stand-in agent: holds the gripper where it is, closes at step ``close_at``, terminates at ``end_at``."""

    def __init__(self, close_at: int | None, end_at: int) -> None:
        self.close_at, self.end_at = close_at, end_at
        self.decisions: list = []
        self.closed_at_obs: dict | None = None

    def reset(self) -> None:
        self.step = 0

    def act(self, obs: dict):
        if self.step == self.end_at:
            return None, SimpleNamespace(mode="terminate")
        closing = self.close_at is not None and self.step >= self.close_at
        if closing and self.closed_at_obs is None:
            self.closed_at_obs = obs
        self.step += 1
        action = {"ee_target_world": np.asarray(obs[ObsKey.EE_POSE_WORLD]).copy(), "gripper": 1.0 if closing else 0.0}
        return action, SimpleNamespace(mode="dense")


@pytest.mark.parametrize(("task", "bar_vertical"), [("cabinet", True), ("dishwasher", False)])
def test_a_handles_axes_point_out_of_the_door_toward_the_robot_and_along_the_bar(task, bar_vertical) -> None:
    env = HomerEnv(task, PHYSICS_ONLY)
    try:
        obs = env.reset(3)
        axes = env.task.target_axes_world(env.model, env.data)
        np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)
        assert abs(axes[2, 2]) > 0.99 if bar_vertical else abs(axes[2, 2]) < 0.01
        offset = grasp_offset(env, obs)
        assert offset[0] > 0.3  # the robot starts well out in front of the door
    finally:
        env.close()


def test_an_episode_records_where_the_gripper_was_when_the_agent_first_closed_it() -> None:
    env = HomerEnv("cabinet", PHYSICS_ONLY)
    try:
        agent = HoldThenClose(close_at=3, end_at=6)
        result = run_episode(env, agent, seed=2)
        ee = np.asarray(agent.closed_at_obs[ObsKey.EE_POSE_WORLD][:3])
        center, bar, outward = env.task.handle_frame_world(env.model, env.data)  # the door never moved
        expected = [(ee - center) @ outward, (ee - center) @ bar]
        assert result.grasp_offset_target_m is not None and result.terminated_by_policy
        np.testing.assert_allclose(np.array(result.grasp_offset_target_m)[[0, 2]], expected, atol=1e-9)
        assert run_episode(env, HoldThenClose(close_at=None, end_at=4), seed=2).grasp_offset_target_m is None
    finally:
        env.close()
