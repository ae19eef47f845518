"""HomerEnv on real MuJoCo physics, the real whole-body controller and offscreen rendering."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.sim.tasks import CubeTask
from homer.clients.sim.tasks.base import Task
from homer_client.geometry import quat_to_matrix

from homer_wbc.robot_model import CAMERAS, RETRACT_Q

PHYSICS_ONLY = EnvConfig(render=False)
GRIPPER_DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # tool z (approach) along world -z


class OneBoxTask(Task):
    """A minimal task of this test file: a 6 cm red box at a seeded x, never solved."""

    name = "one_box"
    max_steps = 5

    def build_scene(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        self.x = float(rng.uniform(0.6, 1.0))
        body = spec.worldbody.add_body(name="box", pos=[self.x, 0.0, 0.03])
        body.add_freejoint()
        body.add_geom(
            name="box_geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03] * 3, density=500, rgba=[0.9, 0.1, 0.1, 1]
        )

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return False

    def target_point_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.body("box").xpos.copy()

    def prompt(self) -> str:
        return "red box"

    def segment_names(self) -> dict[str, str]:
        return {"box": "red_box"}


def _action(position: np.ndarray, gripper: float = 0.0, **extra: object) -> dict:
    return {"ee_target_world": np.concatenate([position, GRIPPER_DOWN]), "gripper": gripper, **extra}


def test_reset_and_step_follow_the_contract() -> None:
    env = HomerEnv("cube", EnvConfig(segmentation=True))
    try:
        assert isinstance(env.task, CubeTask)  # resolved through homer.clients.sim.tasks.make_task
        obs = env.reset(seed=4)
        for when, current in (("reset", obs), ("step", env.step(_action(np.array([0.6, 0.0, 0.3])))[0])):
            assert set(current["rgb"]) == set(CAMERAS), when
            for cam in CAMERAS:
                assert current["rgb"][cam].shape == (128, 128, 3) and current["rgb"][cam].dtype == np.uint8
                assert current["depth"][cam].shape == (128, 128) and current["depth"][cam].dtype == np.float32
                assert (
                    current["segmentation"][cam].shape == (128, 128) and current["segmentation"][cam].dtype == np.int32
                )
                assert current["intrinsics"][cam].shape == (3, 3) and current["intrinsics"][cam].dtype == np.float64
                world_from_camera = current["world_from_camera"][cam]
                assert world_from_camera.shape == (4, 4)
                assert np.allclose(world_from_camera[:3, :3].T @ world_from_camera[:3, :3], np.eye(3), atol=1e-9)
                assert np.linalg.det(world_from_camera[:3, :3]) == pytest.approx(1.0)
            assert current["point_cloud"].shape == (1024, 6) and current["point_cloud"].dtype == np.float32
            assert current["segment_names"] == {0: "background", 1: "green_cube"}
            for key, shape in (("ee_pose_world", (7,)), ("ee_pose_base", (7,)), ("base_pose", (3,)), ("q", (10,))):
                assert current[key].shape == shape and current[key].dtype == np.float64, key
            assert isinstance(current["gripper_opening"], float)
        assert obs["step"] == 0 and current["step"] == 1
        assert np.allclose(obs["q"], RETRACT_Q, atol=1e-9)
        _, success, done, info = env.step(_action(np.array([0.6, 0.0, 0.3])))
        assert success is False and done is False
        assert set(info) >= {"wbc", "target_point_world", "object_poses", "success", "timing"}
        assert info["target_point_world"].shape == (3,) and info["object_poses"]["green_cube"].shape == (7,)
        assert set(info["timing"]) >= {"wbc_s", "physics_s", "render_s", "point_cloud_s", "step_s"}
        assert np.array_equal(env.ee_pose_world(), env.observe()["ee_pose_world"])
    finally:
        env.close()


def test_ee_pose_in_base_frame_matches_the_world_pose() -> None:
    env = HomerEnv("cube", PHYSICS_ONLY)
    env.reset(0)
    for _ in range(8):
        obs, *_ = env.step(_action(np.array([0.7, 0.2, 0.25])))
    x, y, theta = obs["base_pose"]
    world_from_base = np.eye(4)
    world_from_base[:3, :3] = quat_to_matrix([np.cos(theta / 2), 0, 0, np.sin(theta / 2)])
    world_from_base[:3, 3] = [x, y, 0.0]
    in_base = obs["ee_pose_base"][:3]
    assert np.allclose(world_from_base[:3, :3] @ in_base + world_from_base[:3, 3], obs["ee_pose_world"][:3], atol=1e-6)


def _rollout(seed: int, steps: int = 4) -> list[dict]:
    env = HomerEnv("cube")
    try:
        observations = [env.reset(seed)]
        for k in range(steps):
            observations.append(env.step(_action(np.array([0.55 + 0.02 * k, -0.05, 0.3]), gripper=0.5 * (k % 2)))[0])
        return observations
    finally:
        env.close()


def _flatten(obs: dict, prefix: str = "") -> dict[str, np.ndarray]:
    flat: dict[str, np.ndarray] = {}
    for key, value in obs.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}/"))
        else:
            flat[f"{prefix}{key}"] = np.asarray(value)
    return flat


def test_same_seed_same_episode_bitwise_and_different_seeds_differ() -> None:
    first, second, other = _rollout(7), _rollout(7), _rollout(8)
    for a, b in zip(first, second):
        flat_a, flat_b = _flatten(a), _flatten(b)
        assert flat_a.keys() == flat_b.keys()
        for key in flat_a:
            assert flat_a[key].dtype == flat_b[key].dtype and np.array_equal(flat_a[key], flat_b[key]), key
    assert not np.array_equal(first[0]["rgb"]["base1"], other[0]["rgb"]["base1"])
    assert not np.array_equal(first[-1]["point_cloud"], other[-1]["point_cloud"])


def test_whole_body_control_reaches_a_target_beyond_the_arm() -> None:
    env = HomerEnv("cube", PHYSICS_ONLY)
    env.reset(1)
    target = np.array([1.0, 0.3, 0.2])  # ~1 m ahead: the base has to drive
    errors = []
    for _ in range(30):
        obs, _, _, info = env.step(_action(target))
        errors.append(float(np.linalg.norm(obs["ee_pose_world"][:3] - target)))
    assert errors[0] > 0.3
    assert min(errors[:25]) < 0.01, errors
    assert errors[-1] < 0.01
    assert np.linalg.norm(obs["base_pose"][:2]) > 0.2  # the base moved
    assert info["wbc"]["converged"]


def test_arm_only_never_moves_the_base() -> None:
    env = HomerEnv("cube", PHYSICS_ONLY)
    env.reset(2)
    target = np.array([0.55, -0.1, 0.25])
    for _ in range(20):
        obs, *_ = env.step(_action(target, wbc_mode="arm_only"))
        assert np.array_equal(env.q_command[:3], RETRACT_Q[:3])
        assert np.abs(obs["base_pose"]).max() < 1e-3
    assert np.linalg.norm(obs["ee_pose_world"][:3] - target) < 0.01


def test_decoupled_form_drives_the_base_to_its_target() -> None:
    env = HomerEnv("cube", PHYSICS_ONLY)
    env.reset(3)
    base_target = np.array([0.4, -0.3, 0.5])
    ee_target = np.array([0.9, -0.3, 0.3])
    previous = env.q_command[:3]
    for _ in range(25):
        obs, _, _, info = env.step(
            {"base_target": base_target, "ee_target_world": np.concatenate([ee_target, GRIPPER_DOWN]), "gripper": 0.0}
        )
        step = env.q_command[:3] - previous
        assert np.all(np.abs(step) <= np.array([0.05, 0.05, np.pi / 20]) + 1e-12)  # velocity limits x 0.1 s
        previous = env.q_command[:3]
        assert info["wbc"]["mode"] == "arm_only"
    assert np.allclose(env.q_command[:3], base_target, atol=1e-9)
    assert np.allclose(obs["base_pose"], base_target, atol=0.01)
    assert np.linalg.norm(obs["ee_pose_world"][:3] - ee_target) < 0.01


def test_gripper_command_closes_the_gripper() -> None:
    env = HomerEnv("cube", PHYSICS_ONLY)
    obs = env.reset(0)
    hold = obs["ee_pose_world"]
    assert obs["gripper_opening"] < 0.05
    for _ in range(5):
        obs, *_ = env.step({"ee_target_world": hold, "gripper": 1.0})
    assert obs["gripper_opening"] > 0.9
    for _ in range(5):
        obs, *_ = env.step({"ee_target_world": hold, "gripper": 0.0})
    assert obs["gripper_opening"] < 0.1


def test_640x480_renders() -> None:
    env = HomerEnv(OneBoxTask(), EnvConfig(image_size=(480, 640), num_points=512))
    try:
        obs = env.reset(0)
        assert obs["rgb"]["wrist"].shape == (480, 640, 3) and obs["depth"]["base2"].shape == (480, 640)
        assert obs["intrinsics"]["base1"][0, 2] == pytest.approx(319.5)
        assert obs["point_cloud"].shape == (512, 6)
        # The box (and only a little else) is in the cloud, on its surface.
        cloud = obs["point_cloud"]
        box = env.object_poses()["box"]
        near = np.linalg.norm(cloud[:, :3] - box[:3], axis=1) < 0.07
        assert near.sum() > 50
        assert np.abs(cloud[near, :3] - box[:3]).max() < 0.03 + 0.005
        frame = env.render_frame("base1", (240, 320))
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    finally:
        env.close()


def test_a_task_object_and_bad_input() -> None:
    task = OneBoxTask()
    env = HomerEnv(task, PHYSICS_ONLY)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(_action(np.array([0.5, 0.0, 0.3])))
    env.reset(5)
    first_x = task.x
    env.reset(6)
    assert task.x != first_x
    env.reset(5)
    assert task.x == first_x
    good = _action(np.array([0.5, 0.0, 0.3]))
    with pytest.raises(ValueError, match="gripper"):
        env.step({**good, "gripper": 1.5})
    with pytest.raises(ValueError, match="ee_target_world"):
        env.step({**good, "ee_target_world": [0.5, 0.0, 0.3]})
    with pytest.raises(ValueError, match="wbc_mode"):
        env.step({**good, "wbc_mode": "legs"})
    with pytest.raises(ValueError, match="keys"):
        env.step({**good, "base_target": [0, 0, 0], "wbc_mode": "arm_only"})
    with pytest.raises(ValueError, match="options"):
        HomerEnv(task, target="red")
    with pytest.raises(ValueError, match="image_size"):
        EnvConfig(image_size=(0, 10))
    with pytest.raises(ValueError, match="point cloud"):
        EnvConfig(cameras=("wrist",))
    _, _, done, _ = env.step(good)
    for _ in range(task.max_steps - 1):
        _, _, done, _ = env.step(good)
    assert done and env.step_count == task.max_steps
