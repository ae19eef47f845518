"""Scripted experts on the real HomerEnv + whole-body controller, their annotations, and ``homer collect``."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from homer.clients.sim import collect as collect_module
from homer.clients.sim import expert as expert_module
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.sim.expert import (
    DENSE,
    KEYPOSE,
    TERMINATE,
    TERMINATE_STEPS,
    DenseCommander,
    ExpertEpisode,
    expert_plan,
    grasp_yaw_candidates,
    handle_grasp_quat,
    pad_clearance_m,
    run_expert_episode,
)
from homer.clients.sim.tasks import EVALUATION_SEED_START, TASK_NAMES, CubeLiftTask, HingedDoorTask
from homer.clients.sim.tasks.cubes import LIFT_HEIGHT_M, PlacedObject
from homer_client.geometry import quat_angle_between, quat_to_matrix
from homer_client.vocabulary import POLICY_MODE_NAMES, ObsKey, PolicyMode

from homer.cli import main as homer_main
from homer_policy.data.store import open_dataset

PHYSICS_ONLY = EnvConfig(render=False)
EXPERT_SEEDS = range(20)


def _episode(name: str, seed: int, expert_seed: int = 0, **options: object) -> tuple[HomerEnv, ExpertEpisode]:
    return _episode_with(PHYSICS_ONLY, name, seed, expert_seed, **options)


def _episode_with(
    config: EnvConfig, name: str, seed: int, expert_seed: int = 0, **options: object
) -> tuple[HomerEnv, ExpertEpisode]:
    env = HomerEnv(name, config, **options)
    episode = run_expert_episode(env, seed, np.random.default_rng(expert_seed), keep_observations=True)
    return env, episode


# --------------------------------------------------------------------------- geometry helpers


def test_grasp_yaws_follow_the_graspable_faces() -> None:
    cube = PlacedObject("c", "box", (0.02, 0.02, 0.02), (0, 1, 0, 1), (0.7, 0.0), 0.3)
    yaws = grasp_yaw_candidates(cube, 0.3)
    assert len(yaws) == 4 and np.allclose(sorted(np.cos(4 * np.array(yaws))), np.cos(1.2))
    bar = PlacedObject("b", "box", (0.04, 0.015, 0.02), (0, 1, 0, 1), (0.7, 0.0), 0.3)
    yaws = grasp_yaw_candidates(bar, 0.3)
    assert len(yaws) == 2
    for yaw in yaws:  # closing axis along the box's narrow local y = (-sin 0.3, cos 0.3)
        assert abs(np.cos(yaw) * -np.sin(0.3) + np.sin(yaw) * np.cos(0.3)) == pytest.approx(1.0)


def test_pad_clearance_sees_obstacles_on_the_closing_axis() -> None:
    center = np.zeros(2)
    obstacle = [(np.array([0.06, 0.0]), 0.02)]
    assert pad_clearance_m(center, 0.0, obstacle) < 0.0  # a pad lands on it
    assert pad_clearance_m(center, np.pi / 2, obstacle) > 0.01  # turned 90 degrees: clear
    assert pad_clearance_m(center, 0.0, []) == np.inf


def test_handle_grasp_orientation() -> None:
    approach, bar = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    for roll in (-1.0, 1.0):
        R = quat_to_matrix(handle_grasp_quat(approach, bar, roll))
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        np.testing.assert_allclose(R[:, 2], approach, atol=1e-9)  # tool z = approach
        assert abs(R[:, 0] @ bar) < 1e-9  # fingers close across the bar
        assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("task", ["dishwasher", "cabinet"])
def test_the_door_expert_grasps_every_handle_of_a_task_with_one_wrist_roll(task) -> None:
    """Demonstrations mixing the two rolls teach a keypose policy their average (fingers along the bar)."""
    env = HomerEnv(task, PHYSICS_ONLY)
    try:
        closing_in_door_frame = []
        for seed in range(8):
            obs = env.reset(seed)
            first = next(expert_plan(env, obs, np.random.default_rng([seed, collect_module.EXPERT_STREAM])))
            _, _, outward = env.task.handle_frame_world(env.model, env.data)
            up = np.array([0.0, 0.0, 1.0])
            door_from_world = np.stack([outward, np.cross(up, outward), up])
            closing_in_door_frame.append(door_from_world @ quat_to_matrix(first.keypose.target_pose_world[3:])[:, 0])
        first_axis = closing_in_door_frame[0]
        angles = [np.degrees(np.arccos(np.clip(axis @ first_axis, -1.0, 1.0))) for axis in closing_in_door_frame]
        assert max(angles) < 15.0, angles  # the 5-degree approach tilts apart, never the 180-degree roll
    finally:
        env.close()


@pytest.mark.parametrize(("task", "slow_within_m"), [("cabinet", 0.04), ("dishwasher", None)])
def test_the_door_expert_slows_for_the_last_stretch_to_the_handle_where_its_task_asks(task, slow_within_m) -> None:
    """The cabinet's bar is held only when the fingers close within about 2 cm of it along the approach."""
    for seed in range(3):
        env, episode = _episode(task, seed, expert_seed=seed)
        env.close()
        approach = [
            np.asarray(a["ee_target_world"][:3]) for a in episode.actions if a["mode"] == DENSE and a["gripper"] < 0.5
        ]
        grasp = approach[-1]  # the last open step ends within 3 mm of the grasp
        steps_m = np.linalg.norm(np.diff(approach, axis=0), axis=1)
        distance_m = np.linalg.norm(np.asarray(approach[:-1]) - grasp, axis=1)
        far = steps_m[distance_m > 0.06]
        assert far.size >= 1 and far.min() > 0.013  # the approach speed, 1.5-3 cm a step (less 1 mm noise)
        near = steps_m[(distance_m <= 0.035) & (distance_m > 0.01)]
        if slow_within_m is None:
            assert near.size == 0 or near.max() > 0.013
        else:
            assert near.size >= 3 and near.max() < 0.0095  # 5-8 mm a step, plus the noise


def _nearest_cloud_point_m(observation: dict, point_world: np.ndarray) -> float:
    return float(np.linalg.norm(observation[ObsKey.POINT_CLOUD][:, :3] - point_world, axis=1).min())


def test_the_view_keypose_stops_where_the_base_cameras_see_the_handle_then_takes_the_same_pre_grasp() -> None:
    """Cabinet seed 13: from the start pose the handle lies above the base cameras' view."""
    rendered = EnvConfig()
    plain_env, plain = _episode_with(rendered, "cabinet", 13)
    view_env, view = _episode_with(rendered, "cabinet", 13, view_keypose=True)
    plain_env.close()
    view_env.close()
    handle = view.keyposes[0].salient_point_world
    assert len(plain.keyposes) == 1 and len(view.keyposes) == 2
    assert _nearest_cloud_point_m(view.observations[view.keyposes[0].start_step], handle) > 0.04
    assert _nearest_cloud_point_m(view.observations[view.keyposes[1].start_step], handle) < 0.025
    np.testing.assert_array_equal(view.keyposes[1].target_pose_world, plain.keyposes[0].target_pose_world)
    standoff_m = np.linalg.norm(view.keyposes[0].target_pose_world[:3] - view.keyposes[1].target_pose_world[:3])
    assert HingedDoorTask.VIEW_STANDOFF_M[0] <= standoff_m <= HingedDoorTask.VIEW_STANDOFF_M[1]
    assert view.success


def test_the_view_keypose_is_a_boolean_task_option() -> None:
    with pytest.raises(ValueError, match="view_keypose"):
        HomerEnv("cabinet", PHYSICS_ONLY, view_keypose="yes")


def test_dense_commander_arc_keeps_radius_and_turns_with_the_door() -> None:
    rng = np.random.default_rng(0)
    start = np.array([1.0, 0.4, 0.5, 1.0, 0.0, 0.0, 0.0])
    commander = DenseCommander(start, rng, noise_m=0.0, noise_rad=0.0)
    hinge, axis = np.array([1.1, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    pose = start
    for _ in range(10):
        pose = commander.rotate_about(hinge, axis, 0.05)
    assert np.linalg.norm(pose[:2] - hinge[:2]) == pytest.approx(np.linalg.norm(start[:2] - hinge[:2]))
    assert quat_angle_between(pose[3:], start[3:]) == pytest.approx(0.5)
    noisy = DenseCommander(start, np.random.default_rng(1), noise_m=0.001, noise_rad=0.0)
    assert 0 < np.linalg.norm(noisy.hold()[:3] - start[:3]) < 0.01


# --------------------------------------------------------------------------- episodes


@pytest.mark.parametrize("name", TASK_NAMES)
def test_episode_annotations(name: str) -> None:
    """Mode sequence keypose -> dense -> terminate, segments, keypose table, step sizes, salient points."""
    env, episode = _episode(name, seed=1)
    assert episode.success, episode.failure
    task = env.task
    assert task.success(env.model, env.data)
    modes = [a["mode"] for a in episode.actions]
    segments = [a["segment"] for a in episode.actions]
    assert modes[-TERMINATE_STEPS:] == [TERMINATE] * TERMINATE_STEPS and modes.count(TERMINATE) == TERMINATE_STEPS
    first_dense = modes.index(DENSE)
    assert set(modes[:first_dense]) == {KEYPOSE} and set(modes[first_dense:-TERMINATE_STEPS]) == {DENSE}
    assert segments == sorted(segments) and segments[0] == 0 and segments[-1] == 2
    assert all(m in POLICY_MODE_NAMES for m in modes)

    (keypose,) = episode.keyposes
    assert (keypose.start_step, keypose.end_step) == (0, first_dense)
    # The segment ends once the measured pose is within 1 cm (and 5 degrees) of the keypose.
    reached = episode.observations[keypose.end_step]["ee_pose_world"]
    assert np.linalg.norm(reached[:3] - keypose.target_pose_world[:3]) <= 0.01
    assert quat_angle_between(reached[3:], keypose.target_pose_world[3:]) <= np.deg2rad(5.0)
    for t in range(keypose.start_step, keypose.end_step):
        step_m = np.linalg.norm(
            episode.actions[t]["ee_target_world"][:3] - episode.observations[t]["ee_pose_world"][:3]
        )
        assert step_m <= 0.10 + 1e-9
        np.testing.assert_allclose(episode.actions[t]["gripper"], keypose.gripper)
    # Dense moves are small deltas of the commanded target; the gripper closes during the dense part.
    dense_targets = np.array([a["ee_target_world"][:3] for a in episode.actions[first_dense:-TERMINATE_STEPS]])
    assert np.linalg.norm(np.diff(dense_targets, axis=0), axis=1).max() < 0.05
    assert episode.actions[first_dense]["gripper"] == 0.0 and episode.actions[-1]["gripper"] == 1.0

    if isinstance(task, CubeLiftTask):
        cube_xy = np.array(task.target.xy)
        np.testing.assert_allclose(keypose.salient_point_world[:2], cube_xy, atol=1e-3)
        R = quat_to_matrix(keypose.target_pose_world[3:])
        np.testing.assert_allclose(R[:, 2], [0, 0, -1], atol=1e-9)  # gripper down
        assert keypose.target_pose_world[2] > keypose.salient_point_world[2] + 0.05  # above the cube
    else:
        assert isinstance(task, HingedDoorTask)
        task.set_door_angle(env.model, env.data, 0.0)
        center, bar, outward = task.handle_frame_world(env.model, env.data)
        offset = keypose.salient_point_world - center
        assert np.linalg.norm(offset - (offset @ bar) * bar) < 0.005  # on the bar's axis
        assert abs(offset @ bar) < task.geometry.handle_length / 2
        to_pre = keypose.target_pose_world[:3] - keypose.salient_point_world
        assert to_pre @ outward > 0.07  # pre-grasp in front of the handle


def test_same_seeds_same_episode_other_expert_seed_other_demo() -> None:
    _, a = _episode("cube", seed=4, expert_seed=9)
    _, b = _episode("cube", seed=4, expert_seed=9)
    _, c = _episode("cube", seed=4, expert_seed=10)
    assert a.num_steps == b.num_steps
    for x, y in zip(a.actions, b.actions):
        np.testing.assert_array_equal(x["ee_target_world"], y["ee_target_world"])
    assert not np.allclose(a.keyposes[0].target_pose_world, c.keyposes[0].target_pose_world)
    np.testing.assert_allclose(a.keyposes[0].salient_point_world, c.keyposes[0].salient_point_world)


def test_rendering_does_not_change_the_episode() -> None:
    """Physics-only runs (used for the success-rate test) take the same actions as rendered ones."""
    _, physics_only = _episode("cube_distractor", seed=6, expert_seed=3)
    env = HomerEnv("cube_distractor", EnvConfig(image_size=(32, 32), num_points=128))
    rendered = run_expert_episode(env, 6, np.random.default_rng(3))
    env.close()
    assert rendered.success and rendered.num_steps == physics_only.num_steps
    for x, y in zip(rendered.actions, physics_only.actions):
        np.testing.assert_array_equal(x["ee_target_world"], y["ee_target_world"])


def test_cube_specified_red_lifts_the_red_cube() -> None:
    env, episode = _episode("cube_specified", seed=2, target="red")
    assert episode.success
    assert env.data.body("red_cube").xpos[2] > 0.1 and env.data.body("green_cube").xpos[2] < 0.03


@pytest.mark.slow
@pytest.mark.parametrize("name", TASK_NAMES)
def test_expert_succeeds_on_19_of_20_seeds(name: str) -> None:
    """The scripted expert on the real env and WBC (physics only; rendering does not change physics)."""
    env = HomerEnv(name, PHYSICS_ONLY)
    results = [run_expert_episode(env, seed, np.random.default_rng([seed, 7])) for seed in EXPERT_SEEDS]
    successes = sum(r.success for r in results)
    failures = [(r.seed, r.failure) for r in results if not r.success]
    print(f"{name}: expert {successes}/{len(results)}", failures)
    assert successes >= 19, failures


@pytest.mark.slow
def test_the_cube_grasp_rule_lifts_every_resized_box(monkeypatch: pytest.MonkeyPatch) -> None:
    """The cube demonstrations' face choice works on cube_size: the demonstrator picking each box's
    face as it picks a cube's (the nearest to its pre-grasp yaw of all four, not only the narrow
    pair) lifts the boxes of the 20 evaluation scenes, 7.8-7.9 cm long sides included. (It still
    closes at each box's centre height, floored at MIN_PINCH_HEIGHT_M.)"""
    cube_rule = expert_module.grasp_yaw_candidates
    monkeypatch.setattr(  # every box's faces chosen as a cube's: the same function, given a cube of its height
        expert_module,
        "grasp_yaw_candidates",
        lambda target, yaw: cube_rule(replace(target, size=(target.size[2],) * 3), yaw),
    )
    env = HomerEnv("cube_size", PHYSICS_ONLY)
    failures, across_long_sides_m = [], []
    for i in range(20):
        episode = run_expert_episode(env, EVALUATION_SEED_START + i, np.random.default_rng(i))
        if not episode.success:
            failures.append((episode.seed, episode.failure))
        box = env.task.target
        long_axis = np.array([np.cos(box.yaw_rad), np.sin(box.yaw_rad), 0.0])  # local x is the longer side
        close = next(a for a in episode.actions if a["gripper"] == 1.0)
        closing_axis = quat_to_matrix(close["ee_target_world"][3:])[:, 0]
        if abs(closing_axis @ long_axis) > np.cos(np.deg2rad(20.0)):
            across_long_sides_m.append(2 * box.size[0])
    assert not failures, failures
    assert max(across_long_sides_m) > 0.075, across_long_sides_m  # some grasps span a 7.5+ cm side


# --------------------------------------------------------------------------- homer collect


def test_collect_writes_annotated_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "red"
    argv = [
        "collect",
        "--task",
        "cube_specified",
        "--target",
        "red",
        "--episodes",
        "2",
        "--out",
        str(out),
        "--image-size",
        "48",
        "--num-points",
        "256",
        "--seed-start",
        "30",
    ]
    assert homer_main(argv) == 0
    printed = capsys.readouterr().out
    assert "cube_specified: 2/2 attempts succeeded (failure share 0.000)" in printed
    dataset = open_dataset(out)
    assert len(dataset) == 2 and dataset.meta.image_size == (48, 48) and dataset.meta.num_points == 256
    for index, episode in enumerate(dataset):
        assert episode.seed == 30 + index and episode.task == "cube_specified" and episode.success is True
        assert episode.attrs["prompt"] == "red cube" and episode.attrs["target_object"] == "red_cube"
        assert episode.attrs["task_options"] == {"target": "red"}
        modes = episode.modes()
        assert PolicyMode.from_label(modes[0]) == KEYPOSE
        assert [PolicyMode.from_label(m) for m in modes[-3:]] == [TERMINATE] * 3
        keyposes = episode.keyposes()
        assert keyposes["start_step"].tolist() == [0] and keyposes["end_step"][0] == int(np.argmax(modes == 1))
        assert episode["rgb/wrist"].shape == (episode.num_steps, 48, 48, 3)
        assert episode["point_cloud"].shape == (episode.num_steps, 256, 6)
        salient = keyposes["salient_point_world"][0]
        assert abs(salient[2] - 0.02) < 0.003  # the red cube's centre on the floor


def test_collect_discards_failed_attempts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failed attempt (here: the real episode of seed 0, then reported as failed) is not stored."""
    real = expert_module.run_expert_episode

    def first_fails(env, seed, rng, **kwargs):  # type: ignore[no-untyped-def]
        episode = real(env, seed, rng, **kwargs)
        if seed == 0:
            episode.success, episode.failure = False, "forced failure for the test"
        return episode

    monkeypatch.setattr(expert_module, "run_expert_episode", first_fails)
    out = tmp_path / "cube"
    argv = [
        "collect",
        "--task",
        "cube",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--image-size",
        "48",
        "--num-points",
        "256",
    ]
    assert homer_main(argv) == 0
    printed = capsys.readouterr().out
    assert "cube: 1/2 attempts succeeded (failure share 0.500)" in printed and "failed seed 0" in printed
    dataset = open_dataset(out)
    assert [ep.seed for ep in dataset] == [1]


def test_collect_interrupted_then_run_again_records_each_seed_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    real = expert_module.run_expert_episode

    def interrupted_at_seed_2(env, seed, rng, **kwargs):  # type: ignore[no-untyped-def]
        if seed == 2:
            raise KeyboardInterrupt  # Ctrl-C during the third episode
        return real(env, seed, rng, **kwargs)

    out = tmp_path / "cube"
    argv = [
        "collect",
        "--task",
        "cube",
        "--episodes",
        "3",
        "--out",
        str(out),
        "--image-size",
        "48",
        "--num-points",
        "256",
    ]
    monkeypatch.setattr(expert_module, "run_expert_episode", interrupted_at_seed_2)
    with pytest.raises(KeyboardInterrupt):
        homer_main(argv)
    assert [ep.seed for ep in open_dataset(out)] == [0, 1]  # the finished episodes are whole
    monkeypatch.setattr(expert_module, "run_expert_episode", real)
    capsys.readouterr()
    assert homer_main(argv) == 0
    assert "2 seeds already in the dataset, not recorded again: 0..1" in capsys.readouterr().out
    assert sorted(ep.seed for ep in open_dataset(out)) == [0, 1, 2]
    assert homer_main(argv) == 0  # finished: nothing more to record
    assert sorted(ep.seed for ep in open_dataset(out)) == [0, 1, 2]
    # another variant of the task in the same dataset is its own set of seeds
    assert homer_main(["collect", "--task", "cube_size", "--episodes", "1", *argv[5:]]) == 0
    assert sorted((ep.task, ep.seed) for ep in open_dataset(out))[-1] == ("cube_size", 0)
    capsys.readouterr()
    assert homer_main(["info", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["repeated_seeds"] == {}


def test_collect_refuses_evaluation_seeds_and_bad_options(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert homer_main(["collect", "--task", "cube", "--out", str(tmp_path / "a"), "--seed-start", "99990"]) == 2
    assert "held-out evaluation seeds" in capsys.readouterr().err
    assert homer_main(["collect", "--task", "cube", "--out", str(tmp_path / "b"), "--target", "red"]) == 2
    assert "does not take the options" in capsys.readouterr().err
    view_base_arm = ["--variant", "view_keypose=true", "--control", "base_arm"]
    assert homer_main(["collect", "--task", "cabinet", "--out", str(tmp_path / "c"), *view_base_arm]) == 2
    assert "view_keypose is an option of the whole-body door experts" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()
    with pytest.raises(ValueError, match="KEY=VALUE"):
        collect_module.parse_variant(["target"])
    assert collect_module.parse_variant(["target=red", "n=3"]) == {"target": "red", "n": 3}


def test_cube_demonstrations_terminate_only_after_the_full_lift() -> None:
    """The terminate label falls on a finished lift (the gripper at its lift height, held), well
    past the 10 cm success line -- not on the step the cube first crossed it."""
    env, episode = _episode("cube", seed=2)
    assert episode.success, episode.failure
    modes = [a["mode"] for a in episode.actions]
    first_terminate = modes.index(TERMINATE)
    ee_z = episode.observations[first_terminate]["ee_pose_world"][2]
    assert ee_z > LIFT_HEIGHT_M + 0.08, ee_z
    cube_z = env.data.body(env.task.target_body).xpos[2]
    assert cube_z > LIFT_HEIGHT_M + 0.05, cube_z
