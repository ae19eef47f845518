"""The six tasks on real MuJoCo: reset state, success and failure tests, seeded ranges, spacing, doors."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
from homer.clients.sim.tasks import (
    EVALUATION_SEED_START,
    TASK_NAMES,
    CubeLiftTask,
    HingedDoorTask,
    Task,
    make_task,
)
from homer.clients.sim.tasks.cubes import LIFT_HEIGHT_M

from homer_wbc import robot_model as rm

CUBE_TASKS = ("cube", "cube_size", "cube_distractor", "cube_specified")
DOOR_TASKS = ("cabinet", "dishwasher")
SEEDS = range(60)


def build(task: Task, seed: int) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The scene the way ``HomerEnv.reset`` builds it: robot in RETRACT_Q, task initialised."""
    rng = np.random.default_rng(seed)
    spec = rm.build_robot_spec(keyframes=False)
    task.build_scene(spec, rng)
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[rm.controlled_qpos_indices(model)] = rm.RETRACT_Q
    data.ctrl[rm.controlled_actuator_indices(model)] = rm.RETRACT_Q
    mujoco.mj_forward(model, data)
    task.initialize(model, data, rng)
    return model, data


def settle(model: mujoco.MjModel, data: mujoco.MjData, seconds: float) -> None:
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


def lift_body(model: mujoco.MjModel, data: mujoco.MjData, body: str, height_m: float) -> None:
    """Teleport a free body straight up to ``height_m`` (at rest)."""
    joint = model.body(body).jntadr[0]
    adr = model.jnt_qposadr[joint]
    data.qpos[adr + 2] = height_m
    data.qvel[model.jnt_dofadr[joint] : model.jnt_dofadr[joint] + 6] = 0.0
    mujoco.mj_forward(model, data)


def test_make_task_names_and_errors() -> None:
    assert TASK_NAMES == ("cube", "cube_size", "cube_distractor", "cube_specified", "cabinet", "dishwasher")
    for name in TASK_NAMES:
        task = make_task(name)
        assert task.name == name
    assert {make_task(n).max_steps for n in CUBE_TASKS} == {325}
    assert make_task("cabinet").max_steps == 800 and make_task("dishwasher").max_steps == 1000
    with pytest.raises(ValueError, match="unknown task 'drawer'"):
        make_task("drawer")
    with pytest.raises(ValueError, match="target must be one of"):
        make_task("cube_specified", target="blue")
    with pytest.raises(ValueError, match="does not take the options"):
        make_task("cube", target="red")
    assert EVALUATION_SEED_START == 100_000


@pytest.mark.parametrize("name", TASK_NAMES)
def test_reset_state_and_scripted_failure(name: str) -> None:
    """Freshly reset: not solved, and doing nothing for a second leaves it unsolved and still."""
    task = make_task(name)
    model, data = build(task, seed=3)
    assert not task.success(model, data)
    point = task.target_point_world(model, data)
    settle(model, data, 1.0)
    assert not task.success(model, data)
    assert np.linalg.norm(task.target_point_world(model, data) - point) < 2e-3  # objects rest, doors stay shut
    assert set(task.segment_names()) <= {model.body(i).name for i in range(model.nbody)}
    assert isinstance(task.prompt(), str) and task.prompt()


@pytest.mark.parametrize("name", CUBE_TASKS)
def test_cube_success_when_lifted(name: str) -> None:
    task = make_task(name)
    assert isinstance(task, CubeLiftTask)
    model, data = build(task, seed=5)
    lift_body(model, data, task.target_body, LIFT_HEIGHT_M - 0.01)
    assert not task.success(model, data)
    lift_body(model, data, task.target_body, LIFT_HEIGHT_M + 0.01)
    assert task.success(model, data)
    assert task.target_point_world(model, data)[2] == pytest.approx(LIFT_HEIGHT_M + 0.01)


@pytest.mark.parametrize("target, other", [("green", "red"), ("red", "green")])
def test_cube_specified_needs_the_named_cube(target: str, other: str) -> None:
    task = make_task("cube_specified", target=target)
    assert task.prompt() == f"{target} cube"
    model, data = build(task, seed=8)
    lift_body(model, data, f"{other}_cube", 0.3)
    assert not task.success(model, data)  # the wrong cube
    lift_body(model, data, f"{target}_cube", 0.3)
    assert task.success(model, data)
    np.testing.assert_allclose(task.target_point_world(model, data), data.body(f"{target}_cube").xpos)


@pytest.mark.parametrize("name", DOOR_TASKS)
def test_door_success_by_hinge_angle_and_doors_stay_put(name: str) -> None:
    task = make_task(name)
    assert isinstance(task, HingedDoorTask)
    model, data = build(task, seed=2)
    assert task.door_angle_rad(model, data) == 0.0
    task.set_door_angle(model, data, task.success_angle_rad - 0.02)
    assert not task.success(model, data)
    task.set_door_angle(model, data, task.success_angle_rad + 0.02)
    assert task.success(model, data)
    # Damping, friction and the spring keep a door where it is left (and the handle moved with it).
    for angle in (0.25, 0.8):
        task.set_door_angle(model, data, angle)
        handle = task.target_point_world(model, data).copy()
        settle(model, data, 1.0)
        assert abs(task.door_angle_rad(model, data) - angle) < 0.03, (name, angle)
        assert np.linalg.norm(task.target_point_world(model, data) - handle) < 0.02


def test_door_kinematics_match_hinge_geometry() -> None:
    """Opening rotates the handle about the hinge axis: toward the robot (-x), down for the dishwasher."""
    for name in DOOR_TASKS:
        task = make_task(name)
        model, data = build(task, seed=4)
        closed = task.target_point_world(model, data)
        point, axis = task.hinge_axis_world(model, data)
        task.set_door_angle(model, data, 0.4)
        opened = task.target_point_world(model, data)
        assert opened[0] < closed[0] - 0.1
        radial = lambda p: np.linalg.norm((p - point) - ((p - point) @ axis) * axis)  # noqa: E731
        assert radial(opened) == pytest.approx(radial(closed), abs=1e-6)
        _, bar, outward = task.handle_frame_world(model, data)
        assert abs(bar @ outward) < 1e-9 and abs(outward @ axis) < 1e-9
        if name == "dishwasher":
            assert opened[2] < closed[2] - 0.02 and np.allclose(np.abs(bar), [0, 1, 0], atol=1e-9)
        else:
            assert opened[2] == pytest.approx(closed[2]) and np.allclose(bar, [0, 0, 1], atol=1e-9)


def test_seeded_ranges_and_spacing() -> None:
    for seed in SEEDS:
        cube = make_task("cube")
        build_scene_only(cube, seed)
        (obj,) = cube.objects
        assert 0.5 <= obj.xy[0] <= 1.3 and -0.2 <= obj.xy[1] <= 0.2 and obj.size == (0.02, 0.02, 0.02)

        sized = make_task("cube_size")
        build_scene_only(sized, seed)
        (obj,) = sized.objects
        assert 0.5 <= obj.xy[0] <= 1.0 and -0.2 <= obj.xy[1] <= 0.2
        assert np.all(np.array(obj.size) >= [0.02, 0.01, 0.01]) and np.all(np.array(obj.size) <= [0.04, 0.0275, 0.0275])

        distract = make_task("cube_distractor")
        build_scene_only(distract, seed)
        assert [o.body for o in distract.objects] == [
            "green_cube",
            "blue_cylinder",
            "magenta_cylinder",
            "small_red_cube",
        ]
        xy = np.array([o.xy for o in distract.objects])
        assert (
            0.5 <= xy[0, 0] <= 1.0
            and np.all((xy[1:, 0] >= 0.6) & (xy[1:, 0] <= 0.9))
            and np.all(np.abs(xy[:, 1]) <= 0.2)
        )
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(4, 1)]
        assert gaps.min() >= 0.05

        specified = make_task("cube_specified")
        build_scene_only(specified, seed)
        xy = np.array([o.xy for o in specified.objects])
        assert np.all((xy[:, 0] >= 0.5) & (xy[:, 0] <= 0.9)) and np.all(np.abs(xy[:, 1]) <= 0.2)
        assert np.linalg.norm(xy[0] - xy[1]) >= 0.06

        for name, dx_range in (("cabinet", (0.1, 0.8)), ("dishwasher", (0.1, 0.7))):
            door = make_task(name)
            build_scene_only(door, seed)
            dx, dy = door.offset_xy
            assert dx_range[0] <= dx <= dx_range[1] and -0.5 <= dy <= 0.5
            assert door.front_x_m == pytest.approx(1.0 + dx)


def build_scene_only(task: Task, seed: int) -> mujoco.MjSpec:
    spec = rm.build_robot_spec(keyframes=False)
    task.build_scene(spec, np.random.default_rng(seed))
    return spec


def test_distractor_spacing_is_reached_by_rejection_not_by_luck() -> None:
    """The 5 cm rule binds: without it, some draws from the same ranges would violate it."""
    rng = np.random.default_rng(0)
    close = 0
    for _ in range(200):
        xy = rng.uniform([0.5, -0.2], [1.0, 0.2], size=(1, 2))
        xy = np.vstack([xy, rng.uniform([0.6, -0.2], [0.9, 0.2], size=(3, 2))])
        close += np.linalg.norm(xy[:, None] - xy[None], axis=-1)[np.triu_indices(4, 1)].min() < 0.05
    assert close > 20


@pytest.mark.parametrize("name", TASK_NAMES)
def test_same_seed_same_scene_different_seed_different_scene(name: str) -> None:
    def scene(seed: int) -> tuple[dict, np.ndarray]:
        task = make_task(name)
        model, data = build(task, seed)
        bodies = [b for b in task.segment_names()]
        return task.describe(), np.concatenate([data.body(b).xpos for b in bodies])

    (desc_a, pos_a), (desc_b, pos_b), (desc_c, pos_c) = scene(11), scene(11), scene(12)
    assert desc_a == desc_b and np.array_equal(pos_a, pos_b)
    assert desc_a != desc_c and not np.allclose(pos_a, pos_c)


@pytest.mark.parametrize("name", DOOR_TASKS)
def test_doors_out_of_reach_and_the_base_bumps_into_them(name: str) -> None:
    task = make_task(name)
    for seed in SEEDS:
        model, data = build(task, seed)
        handle = task.target_point_world(model, data)
        assert np.hypot(handle[0], handle[1]) > 1.0  # beyond the Gen3's ~0.9 m reach from the start
    # Drive the base's servo target 10 cm into the carcass: contact (conaffinity bit 2) stops the
    # base at the front (its bumper, 3 cm beyond the body, rests on the plinth).
    model, data = build(task, seed=0)
    for i in range(model.ngeom):
        if model.geom_bodyid[i] in {model.body(b).id for b in task.segment_names()}:
            assert model.geom_conaffinity[i] & 2
    data.ctrl[model.actuator("joint_y").id] = task.offset_xy[1]
    data.ctrl[model.actuator("joint_x").id] = task.front_x_m - rm.BASE_HALF_EXTENTS_M[0] + 0.10
    settle(model, data, 4.0)
    bumper_front = data.body("base_link").xpos[0] + rm.BASE_HALF_EXTENTS_M[0] + 0.03
    assert task.front_x_m - 0.03 < bumper_front < task.front_x_m + 0.01
    assert abs(task.door_angle_rad(model, data)) < 0.05
