"""The agent's missed-grasp recovery on the real simulator: what the fingers read when they hold
something and when they close on nothing, and a real empty close backed off from and retried."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from types import SimpleNamespace

import numpy as np
import pytest
from homer.clients.evaluation.episode import run_episode
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.sim.expert import run_expert_episode

from homer_policy.agent import AgentConfig, HybridAgent


@pytest.mark.slow
@pytest.mark.parametrize("task, seeds", [("cube", [0]), ("cube_size", [0, 1, 3]), ("cabinet", [0])])
def test_fingers_holding_an_object_read_below_the_empty_grasp_closure(task, seeds) -> None:
    """The scripted experts' grasps, until the task succeeds: the closure never reaches
    ``AgentConfig.empty_grasp_closure`` while the gripper holds the object (a wrong threshold
    would make the agent drop every grasp)."""
    env = HomerEnv(task, EnvConfig(render=False, point_cloud=False))
    threshold = AgentConfig().empty_grasp_closure
    for seed in seeds:
        held: list[float] = []

        def on_step(obs, action) -> None:
            if action["gripper"] >= 0.5 and not env.task.success(env.model, env.data):
                held.append(float(obs["gripper_opening"]))

        episode = run_expert_episode(env, seed, np.random.default_rng(seed), on_step=on_step)
        assert episode.success, episode.failure
        steady = held[1:]  # the first closed step's observation is from before the close took effect
        assert len(steady) >= 3 and max(steady) < threshold, (task, seed, max(steady))


class AsidePreGrasp:
    """A keypose policy whose every keypose is ``position`` (10 cm above and 15 cm beside the cube)."""

    def __init__(self, position: np.ndarray, quaternion: np.ndarray) -> None:
        self.position, self.quaternion, self.calls = position, quaternion, 0

    def predict(self, point_cloud, proprio, salient_point=None):
        self.calls += 1
        return SimpleNamespace(position=self.position, quaternion=self.quaternion, gripper=0.0, next_mode="dense")


class Close:
    """A dense policy that closes the gripper where it is."""

    def predict(self, images, proprio):
        chunk = np.zeros((16, 7))
        chunk[:, 6] = 1.0
        return SimpleNamespace(actions=chunk, modes=np.ones(16, int))


@pytest.mark.slow
def test_a_real_empty_close_is_backed_off_from_and_retried_up_to_the_limit() -> None:
    env = HomerEnv("cube", EnvConfig(image_size=(32, 32)))
    obs = env.reset(100000)
    cube = env.task.target_point_world(env.model, env.data)
    keypose = AsidePreGrasp(cube + np.array([0.0, 0.15, 0.10]), np.asarray(obs["ee_pose_world"][3:]))
    agent = HybridAgent(keypose, Close(), AgentConfig(execute_steps=4, regrasps=2, max_keypose_steps=30))
    result = run_episode(env, agent, 100000, max_steps=120)
    assert not result.success and result.regrasps == 2
    assert keypose.calls == 3  # the first keypose and one after each back-off
    regrasp_targets = [d["target"] for d in agent.decisions if d["mode"] == "regrasp"]
    assert len(regrasp_targets) == 2 and all(t[2] > keypose.position[2] + 0.04 for t in regrasp_targets)
    # past the limit the gripper stays closed on nothing, as the dense policy asks
    assert agent.mode == "dense" and agent._gripper == 1.0 and result.steps == 120
