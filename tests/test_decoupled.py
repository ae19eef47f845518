"""Decoupled control (base + arm): the experts' demonstrations, their 10-wide dense rows, and the
agent that runs HoMeR (B+A) and DP (B+A) -- the base moves only in a base keypose or a dense row."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from homer.clients.sim.collect import CollectConfig, collect
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.sim.expert import BASE_KEYPOSE, KEYPOSE, expert_plan, run_expert_episode
from homer.clients.sim.expert_decoupled import (
    PARKING_SPREAD,
    decoupled_plan,
    parking_offset,
    pre_manipulation_base_pose,
)
from homer_client.geometry import compose_planar, pose_from_planar_frame, yaw_to_quat
from homer_client.vocabulary import ControlForm, ObsKey, PolicyMode

from homer.cli import main
from homer_policy.agent import AgentConfig, apply_delta
from homer_policy.data.readers import DenseSamples, KeyposeSamples
from homer_policy.data.store import DatasetError, open_dataset
from homer_policy.decoupled_agent import DecoupledAgent, base_goal_for
from homer_policy.tiny import DENSE, save_dense, save_keypose

SEED = 3


@pytest.fixture(scope="module")
def base_arm_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One decoupled cube demonstration (small images)."""
    out = tmp_path_factory.mktemp("data") / "cube_base_arm"
    assert (
        collect(CollectConfig(task="cube", out=out, episodes=1, seed_start=SEED, image_size=32, control="base_arm"))
        == 0
    )
    return out


def test_a_decoupled_demonstration_parks_the_base_then_moves_the_arm_with_the_base_command_still() -> None:
    env = HomerEnv("cube", EnvConfig(render=False))
    commanded_bases: list[np.ndarray] = []
    steps: list[dict] = []

    def on_step(obs: dict, action: dict) -> None:
        steps.append(action)

    original_step = env.step

    def step(action: dict):  # what the base is commanded to after each step
        out = original_step(action)
        commanded_bases.append(env.q_command[:3].copy())
        return out

    env.step = step  # type: ignore[method-assign]
    try:
        episode = run_expert_episode(env, SEED, np.random.default_rng(SEED), on_step=on_step, plan_fn=decoupled_plan)
    finally:
        env.close()
    assert episode.success, episode.failure
    modes = [a["mode"] for a in steps]
    parked = modes.index(KEYPOSE)  # the first arm step
    assert set(modes[:parked]) == {BASE_KEYPOSE} and BASE_KEYPOSE not in modes[parked:]
    assert episode.keyposes[0].start_step == 0 and episode.keyposes[0].end_step == parked
    goal = steps[parked]["base_target"]
    assert all(np.array_equal(a["base_target"], goal) for a in steps[parked:])
    # while driving, the base target moves one control period's worth at a time, at most
    moves = np.abs(np.diff([a["base_target"] for a in steps[:parked]], axis=0))
    assert (moves <= np.asarray(env.config.wbc.base_velocity_limit) / env.config.control_hz + 1e-12).all()
    # from the first arm step on, the base command does not move at all
    assert all(np.array_equal(q, commanded_bases[parked - 1]) for q in commanded_bases[parked:])
    assert np.linalg.norm(commanded_bases[parked - 1][:2] - goal[:2]) < 0.011
    # while the base drove, the arm was held at one pose in its frame
    assert all(np.array_equal(a["ee_target_base"], steps[0]["ee_target_base"]) for a in steps[:parked])


def test_the_expert_parks_apart_each_seed_within_the_spread_and_keeps_the_whole_body_plans_draws() -> None:
    env = HomerEnv("dishwasher", EnvConfig(render=False))
    offsets = []
    try:
        for seed in (3, 4, 5):
            obs = env.reset(seed)
            pre_grasp = next(expert_plan(env, obs, np.random.default_rng(seed))).keypose.target_pose_world
            first = next(decoupled_plan(env, obs, np.random.default_rng(seed)))
            parked = base_goal_for(first.keypose.target_pose_world, first.ee_target_base)
            base_now = np.asarray(obs[ObsKey.BASE_POSE])
            nominal = pre_manipulation_base_pose(env.task, env, base_now, pre_grasp)
            # the same pre-grasp draw as the whole-body plan, moved by the seed's own offset
            offset = parking_offset(np.random.default_rng(seed).spawn(1)[0])
            expected = pre_manipulation_base_pose(env.task, env, base_now, pre_grasp, offset=offset)
            np.testing.assert_allclose(parked, expected, atol=1e-9)
            ahead = np.array([math.cos(nominal[2]), math.sin(nominal[2])])
            shift = parked[:2] - nominal[:2]
            measured = np.array([-shift @ ahead, shift @ np.array([-ahead[1], ahead[0]]), parked[2] - nominal[2]])
            np.testing.assert_allclose(measured, offset, atol=1e-9)
            assert (np.abs(measured) <= np.asarray(PARKING_SPREAD)).all()
            offsets.append(measured)
    finally:
        env.close()
    assert min(np.linalg.norm(a[:2] - b[:2]) for i, a in enumerate(offsets) for b in offsets[i + 1 :]) > 1e-3


def test_decoupled_dense_rows_recompose_the_base_and_arm_targets(base_arm_data: Path) -> None:
    samples = DenseSamples(base_arm_data, horizon=8, all_steps=True)
    assert samples.control is ControlForm.BASE_ARM and samples.action_dim == 10
    episode = open_dataset(base_arm_data).episode(0)
    base_targets = np.asarray(episode["action/base_target"][:])
    arm_targets = np.asarray(episode["action/ee_target_base"][:])
    first = samples[0]["actions"].astype(np.float64)  # step 0: relative to what was measured there
    base = np.asarray(episode[ObsKey.BASE_POSE][0])
    arm = np.asarray(episode[ObsKey.EE_POSE_BASE][0])
    for k in range(8):
        base = compose_planar(base, first[k, :3])
        arm = apply_delta(arm, first[k, 3:9])
        np.testing.assert_allclose(base, base_targets[k], atol=2e-5)  # float32 rows
        np.testing.assert_allclose(arm[:3], arm_targets[k, :3], atol=2e-5)
        assert abs(abs(float(arm[3:] @ arm_targets[k, 3:])) - 1.0) < 1e-6
        assert first[k, 9] == pytest.approx(float(episode["action/gripper"][k]))
    assert set(samples[0]["modes"]) <= {PolicyMode.DENSE.label, PolicyMode.TERMINATE.label}  # the baseline's view


def test_keypose_samples_label_the_base_keypose_with_its_arrival_pose(base_arm_data: Path) -> None:
    samples = KeyposeSamples(base_arm_data)
    episode = open_dataset(base_arm_data).episode(0)
    table = episode.keyposes()
    assert samples.control is ControlForm.BASE_ARM and table["start_step"].shape[0] == 2
    assert list(episode.modes()[: int(table["end_step"][0])]) == [PolicyMode.BASE_KEYPOSE.label] * int(
        table["end_step"][0]
    )
    first = samples[0]
    assert first["next_mode"] == PolicyMode.KEYPOSE.label  # after parking, the arm's keypose
    # the arrival pose is the held arm carried by the base to its goal
    goal = np.asarray(episode["action/base_target"][int(table["end_step"][0])])  # where it parked
    held = np.asarray(episode["action/ee_target_base"][0])
    arrival = pose_from_planar_frame(goal, held)
    np.testing.assert_allclose(first["target_position"], arrival[:3], atol=1e-6)


def test_a_dataset_mixing_control_forms_is_refused_by_name(base_arm_data: Path, tmp_path: Path) -> None:
    mixed = tmp_path / "mixed"
    assert collect(CollectConfig(task="cube", out=mixed, episodes=1, seed_start=SEED, image_size=32)) == 0
    assert (
        collect(CollectConfig(task="cube", out=mixed, episodes=1, seed_start=SEED, image_size=32, control="base_arm"))
        == 0
    )
    assert len(open_dataset(mixed)) == 2  # the same seed in both forms
    with pytest.raises(
        DatasetError, match="mix control forms .*whole_body.*base_arm|mix control forms .*base_arm.*whole_body"
    ):
        DenseSamples(mixed)


def test_the_base_goal_puts_the_held_end_effector_on_the_keypose() -> None:
    held = np.concatenate([[0.5, -0.05, 0.4], yaw_to_quat(0.2)])
    base = np.array([1.2, -0.7, 2.5])
    keypose = pose_from_planar_frame(base, held)
    np.testing.assert_allclose(base_goal_for(keypose, held), base, atol=1e-12)
    np.testing.assert_allclose(compose_planar(np.zeros(3), [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(
        compose_planar([0.0, 0.0, math.pi / 2], [0.1, 0.0, 0.0]), [0.0, 0.1, math.pi / 2], atol=1e-12
    )


class _ScriptedKeyposes:
    """A keypose predictor that answers from a list: (pose (7,) world, next mode)."""

    def __init__(self, answers: list[tuple[np.ndarray, PolicyMode]]) -> None:
        self.answers = list(answers)

    def predict(self, point_cloud, proprio, salient_point=None):
        pose, next_mode = self.answers.pop(0)
        return SimpleNamespace(position=pose[:3], quaternion=pose[3:], gripper=0.0, next_mode=next_mode)


def test_the_decoupled_agent_never_moves_the_base_during_an_arm_keypose() -> None:
    env = HomerEnv("cube", EnvConfig(image_size=(32, 32)))
    try:
        obs = env.reset(SEED)
        held = np.asarray(obs[ObsKey.EE_POSE_BASE])
        base_goal = np.array([0.25, 0.1, 0.3])
        arrival = pose_from_planar_frame(base_goal, held)
        arm_goal = arrival.copy()
        arm_goal[:3] += [0.05, 0.0, -0.1]  # the arm reaches forward and down, the base parked
        keyposes = _ScriptedKeyposes([(arrival, PolicyMode.KEYPOSE), (arm_goal, PolicyMode.TERMINATE)])
        agent = DecoupledAgent(keyposes, None, dataclasses.replace(AgentConfig(), cameras=("base1",)))
        modes, bases = [], []
        for _ in range(200):
            action, step = agent.act(obs)
            if action is None:
                break
            modes.append(step.mode)
            obs, _, _, _ = env.step(action)
            bases.append(env.q_command[:3].copy())
        assert modes[0] is PolicyMode.BASE_KEYPOSE and PolicyMode.KEYPOSE in modes and agent.done
        arm_steps = [i for i, m in enumerate(modes) if m is PolicyMode.KEYPOSE]
        parked = bases[arm_steps[0] - 1]
        assert np.linalg.norm(parked[:2] - base_goal[:2]) < 0.02
        assert all(np.array_equal(bases[i], parked) for i in arm_steps)  # the base command holds
        np.testing.assert_allclose(obs[ObsKey.EE_POSE_WORLD][:3], arm_goal[:3], atol=0.02)
    finally:
        env.close()


def test_the_policy_service_refuses_keypose_and_dense_checkpoints_of_two_control_forms(tmp_path: Path, capsys) -> None:
    keypose = save_keypose(tmp_path / "keypose")
    dense = save_dense(tmp_path / "dense", dataclasses.replace(DENSE, control="base_arm", action_dim=10))
    code = main(["policy", "serve", "--keypose", str(keypose), "--dense", str(dense), "--port", "0"])
    assert code == 2
    assert "keypose policy is whole_body and the dense one base_arm" in capsys.readouterr().err
