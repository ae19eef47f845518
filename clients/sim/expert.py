"""Scripted experts for the six tasks, with HoMeR's annotations (keypose / dense / terminate).

An expert acts through a policy's interface (``env.step({"ee_target_world": (7,) world frame,
"gripper": float})``) and labels each step: keypose segments (an absolute target and its salient
point, approached by ``homer_wbc.interpolation`` steps until ``keypose_reached``), dense segments
(noisy per-step deltas), then ``TERMINATE_STEPS`` holding once the motion is done. Its variety
comes from the episode's ``rng``; it reads privileged simulator state (object poses, hinge axes).
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import mujoco
import numpy as np
from homer.clients.sim.tasks import CubeLiftTask, HingedDoorTask, Task
from homer.clients.sim.tasks.cubes import LIFT_HEIGHT_M, PlacedObject
from homer_client.geometry import (
    matrix_to_quat,
    quat_angle_between,
    quat_from_axis_angle,
    quat_from_rotvec,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
)
from homer_client.vocabulary import ObsKey

from homer_wbc.interpolation import interpolation_step, keypose_reached
from homer_wbc.robot_model import FINGER_OPEN_GAP_M

KEYPOSE, DENSE, TERMINATE, BASE_KEYPOSE = "keypose", "dense", "terminate", "base_keypose"
TERMINATE_STEPS = 3
FINISH_HOLD_STEPS = 3  # steps a plan keeps going after its motion is done, before it ends
ALIGNED_RAD = np.deg2rad(3.0)  # the descent ends once the gripper is this close to the grasp yaw
KEYPOSE_STEP_LIMIT = 80  # control steps a keypose segment may take before the expert gives up
GRIPPER_DOWN = np.diag([1.0, -1.0, -1.0])  # tool x = world x, tool z (approach) = world -z
PAD_HALF_WIDTH_M = 0.012  # finger pad half-size along its closing face
PAD_THICKNESS_M = 0.012
MIN_PINCH_HEIGHT_M = 0.022  # the pads reach 1.8 cm below the pinch point: stay off the floor


class StepEnv(Protocol):
    """What an expert needs from the environment (``homer.clients.sim.env.HomerEnv`` provides it)."""

    model: mujoco.MjModel
    data: mujoco.MjData
    task: Task

    def reset(self, seed: int) -> dict[str, Any]: ...

    def step(self, action: Mapping[str, Any]) -> tuple[dict[str, Any], bool, bool, dict[str, Any]]: ...


class ExpertFailure(RuntimeError):
    """The scripted expert could not carry on (a keypose out of reach, a missed grasp, ...)."""


@dataclass(frozen=True)
class KeyposeGoal:
    """One keypose: target pose (7,) world, gripper command, salient point (3,) world, speed."""

    target_pose_world: np.ndarray
    gripper: float
    salient_point_world: np.ndarray
    max_step_m: float


@dataclass(frozen=True)
class PlannedAction:
    """The action a plan asks for at one step, and the mode it belongs to."""

    ee_target_world: np.ndarray  # (7,) position + quaternion, world
    gripper: float
    mode: str  # KEYPOSE, DENSE or (decoupled) BASE_KEYPOSE
    keypose: KeyposeGoal | None = None
    # Decoupled form (``homer.clients.sim.expert_decoupled``): the base's target (x, y, theta)
    # world and the end-effector target in the frame of the base command.
    base_target: np.ndarray | None = None
    ee_target_base: np.ndarray | None = None


@dataclass(frozen=True)
class KeyposeAnnotation:
    """A keypose segment: steps ``[start_step, end_step)`` move to ``target_pose_world``."""

    start_step: int
    end_step: int
    target_pose_world: np.ndarray
    gripper: float
    salient_point_world: np.ndarray


@dataclass
class ExpertEpisode:
    """One demonstration: per-step actions (with ``mode`` and ``segment``), keyposes, outcome.

    ``observations`` is filled only when ``run_expert_episode(keep_observations=True)``.
    """

    task: str
    seed: int
    success: bool = False
    failure: str | None = None
    actions: list[dict[str, Any]] = field(default_factory=list)
    keyposes: list[KeyposeAnnotation] = field(default_factory=list)
    observations: list[dict[str, Any]] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        return len(self.actions)


Plan = Generator[PlannedAction, dict[str, Any], None]


# --------------------------------------------------------------------------- primitives


def _pose(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    return np.concatenate([np.asarray(position, float), quat_normalize(quaternion)])


def _rotate_pose_about_axis(pose: np.ndarray, point: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """``pose`` moved rigidly by the rotation of ``angle_rad`` about the line ``point + s axis``."""
    rot = quat_from_axis_angle(axis, angle_rad)
    position = point + quat_to_matrix(rot) @ (pose[:3] - point)
    return _pose(position, quat_multiply(rot, pose[3:]))


class DenseCommander:
    """The commanded end-effector target of a dense run: starts at the measured pose, then moves by deltas.

    Every move adds zero-mean Gaussian noise (``noise_m`` per axis on the position, a rotation
    vector of ``noise_rad`` per axis on the orientation, world frame) to the commanded delta.
    """

    def __init__(self, measured_pose_world: np.ndarray, rng: np.random.Generator, noise_m: float, noise_rad: float):
        self.pose = np.array(measured_pose_world, dtype=np.float64)
        self._rng = rng
        self._noise_m = noise_m
        self._noise_rad = noise_rad

    def _perturb(self, pose: np.ndarray) -> np.ndarray:
        position = pose[:3] + self._rng.normal(0.0, self._noise_m, 3)
        quaternion = quat_multiply(quat_from_rotvec(self._rng.normal(0.0, self._noise_rad, 3)), pose[3:])
        return _pose(position, quaternion)

    def toward(self, goal_pose: np.ndarray, max_step_m: float, max_step_rad: float = np.deg2rad(10.0)) -> np.ndarray:
        """Move the target at most ``max_step_m`` / ``max_step_rad`` toward ``goal_pose`` (plus noise)."""
        self.pose = self._perturb(interpolation_step(self.pose, goal_pose, max_step_m, max_step_rad))
        return self.pose.copy()

    def rotate_about(self, point: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
        """Rotate the target about a world axis line (plus noise)."""
        self.pose = self._perturb(_rotate_pose_about_axis(self.pose, point, axis, angle_rad))
        return self.pose.copy()

    def hold(self) -> np.ndarray:
        """Keep the target (plus noise, which does not accumulate)."""
        return self._perturb(self.pose)


def execute_keypose(obs: dict[str, Any], goal: KeyposeGoal) -> Generator[PlannedAction, dict[str, Any], dict[str, Any]]:
    """Keypose segment: interpolate from the measured pose until ``keypose_reached``; returns the last obs."""
    steps = 0
    while not keypose_reached(obs[ObsKey.EE_POSE_WORLD], goal.target_pose_world):
        if steps >= KEYPOSE_STEP_LIMIT:
            error_m = float(np.linalg.norm(obs[ObsKey.EE_POSE_WORLD][:3] - goal.target_pose_world[:3]))
            raise ExpertFailure(f"keypose not reached in {KEYPOSE_STEP_LIMIT} steps ({error_m:.3f} m away)")
        target = interpolation_step(obs[ObsKey.EE_POSE_WORLD], goal.target_pose_world, max_step_m=goal.max_step_m)
        obs = yield PlannedAction(target, goal.gripper, KEYPOSE, goal)
        steps += 1
    return obs


# --------------------------------------------------------------------------- cubes


def _wrap(angle_rad: float) -> float:
    return float((angle_rad + np.pi) % (2 * np.pi) - np.pi)


def _object_yaw(data: mujoco.MjData, body: str) -> float:
    rot = data.body(body).xmat.reshape(3, 3)
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def grasp_yaw_candidates(target: PlacedObject, yaw_rad: float) -> list[float]:
    """Gripper-down yaws (rad) whose closing axis (tool x) is normal to a pair of graspable faces.

    A cube is graspable across either horizontal axis (yaws ``yaw + k pi/2``); an elongated box
    only across its narrow local y (``yaw + pi/2 + k pi``), since its local x may exceed the 8.5 cm
    opening.
    """
    hx, hy = target.size[0], target.size[1]
    if abs(hx - hy) < 1e-9:
        return [_wrap(yaw_rad + k * np.pi / 2) for k in range(4)]
    narrow = yaw_rad + (np.pi / 2 if hx > hy else 0.0)
    return [_wrap(narrow + k * np.pi) for k in range(2)]


def pad_clearance_m(center_xy: np.ndarray, yaw_rad: float, obstacles: list[tuple[np.ndarray, float]]) -> float:
    """Smallest gap (m) between the open finger pads at ``center_xy``/``yaw_rad`` and any obstacle circle.

    Pads are approximated by circles of radius ``PAD_HALF_WIDTH_M`` at ``+-(gap/2 + thickness/2)``
    along the closing axis; obstacles are ``(centre xy, footprint radius)``.
    """
    if not obstacles:
        return np.inf
    axis = np.array([np.cos(yaw_rad), np.sin(yaw_rad)])
    offset = FINGER_OPEN_GAP_M / 2 + PAD_THICKNESS_M / 2
    gaps = [
        float(np.linalg.norm(center_xy + sign * offset * axis - xy)) - radius - PAD_HALF_WIDTH_M
        for sign in (1.0, -1.0)
        for xy, radius in obstacles
    ]
    return min(gaps)


def choose_grasp_yaw(
    candidates: list[float],
    reference_yaw_rad: float,
    clearance: Callable[[float], float],
    min_clearance_m: float = 0.008,
) -> float:
    """The candidate nearest ``reference_yaw_rad`` (the smallest wrist turn) among those whose pads
    clear the obstacles by ``min_clearance_m``; if none does, the clearest candidate."""
    clear = [y for y in candidates if clearance(y) >= min_clearance_m]
    if clear:
        return float(min(clear, key=lambda y: abs(_wrap(y - reference_yaw_rad))))
    return float(max(candidates, key=clearance))


def _gripper_down_quat(yaw_rad: float) -> np.ndarray:
    """Gripper pointing down (tool z = -world z) with its closing axis (tool x) at ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return matrix_to_quat(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ GRIPPER_DOWN)


def cube_plan(env: StepEnv, task: CubeLiftTask, obs: dict[str, Any], rng: np.random.Generator) -> Plan:
    """Keypose to a pre-grasp pose above the target, then dense: descend, close, lift."""
    data = env.data
    target = task.target
    center = data.body(task.target_body).xpos.copy()
    base_xy = np.asarray(obs["q"][:2], dtype=np.float64)
    reach_yaw = float(np.arctan2(center[1] - base_xy[1], center[0] - base_xy[0]))
    obstacles = [(data.body(o.body).xpos[:2].copy(), o.footprint_radius_m) for o in task.obstacles]

    # Pre-grasp yaw: the closing axis across the reach direction, give or take 15 degrees -- a
    # function of where the cube is, not of how it is turned. The grasp yaw is the face-aligned
    # yaw nearest to it (clear of distractors); the gripper turns to it while descending, in the
    # dense segment, where the wrist camera sees the cube up close.
    pre_yaw = reach_yaw + np.pi / 2 + rng.uniform(-np.pi / 12, np.pi / 12)
    yaw = choose_grasp_yaw(
        grasp_yaw_candidates(target, _object_yaw(data, task.target_body)),
        reference_yaw_rad=pre_yaw,
        clearance=lambda y: pad_clearance_m(center[:2], y, obstacles),
    )
    closing_axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    along_pads = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    grasp_position = center + rng.uniform(-0.004, 0.004) * closing_axis + rng.uniform(-0.006, 0.006) * along_pads
    grasp_position[2] = max(center[2] + rng.uniform(-0.004, 0.004), MIN_PINCH_HEIGHT_M)
    grasp_pose = _pose(grasp_position, _gripper_down_quat(yaw))

    # Pre-grasp: above the grasp point, the approach tilted up to 20 degrees toward the robot.
    tilt = rng.uniform(0.0, np.deg2rad(20.0))
    azimuth = reach_yaw + np.pi + rng.uniform(-np.pi / 3, np.pi / 3)
    approach_up = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    pre_grasp = _pose(grasp_position + rng.uniform(0.08, 0.16) * approach_up, _gripper_down_quat(pre_yaw))
    goal = KeyposeGoal(pre_grasp, 0.0, center.copy(), max_step_m=rng.uniform(0.06, 0.10))
    obs = yield from execute_keypose(obs, goal)

    dense = DenseCommander(obs[ObsKey.EE_POSE_WORLD], rng, noise_m=0.0012, noise_rad=0.004)
    descend_speed = rng.uniform(0.015, 0.03)
    while (
        np.linalg.norm(dense.pose[:3] - grasp_position) > 0.003
        or quat_angle_between(dense.pose[3:], grasp_pose[3:]) > ALIGNED_RAD
    ):
        obs = yield PlannedAction(dense.toward(grasp_pose, descend_speed), 0.0, DENSE)
    for _ in range(int(rng.integers(1, 3))):  # let the arm settle at the grasp point
        obs = yield PlannedAction(dense.toward(grasp_pose, descend_speed), 0.0, DENSE)
    for _ in range(int(rng.integers(5, 8))):
        obs = yield PlannedAction(dense.hold(), 1.0, DENSE)
    lift_speed = rng.uniform(0.02, 0.04)
    lift_pose = grasp_pose.copy()
    lift_pose[2] = LIFT_HEIGHT_M + rng.uniform(0.10, 0.18)
    while np.linalg.norm(dense.pose[:3] - lift_pose[:3]) > 0.003:
        obs = yield PlannedAction(dense.toward(lift_pose, lift_speed), 1.0, DENSE)
    for _ in range(FINISH_HOLD_STEPS):
        obs = yield PlannedAction(dense.hold(), 1.0, DENSE)
    if not task.success(env.model, data):
        raise ExpertFailure(
            f"lifted the gripper but the {task.prompt()} is at z = {data.body(task.target_body).xpos[2]:.3f} m"
        )


# --------------------------------------------------------------------------- doors


def handle_grasp_quat(approach: np.ndarray, bar: np.ndarray, roll_sign: float) -> np.ndarray:
    """Gripper orientation approaching along ``approach`` with the fingers closing across the bar.

    Tool z = ``approach``; tool x (closing) = ``roll_sign * normalize(approach x bar)``; tool
    y = z x x. ``roll_sign`` (+-1) picks between the two equivalent wrist rolls.
    """
    z_axis = approach / np.linalg.norm(approach)
    x_axis = np.cross(z_axis, bar)
    x_axis = roll_sign * x_axis / np.linalg.norm(x_axis)
    return matrix_to_quat(np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis]))


def one_roll_handle_grasp_quat(approach: np.ndarray, bar: np.ndarray) -> np.ndarray:
    """Of :func:`handle_grasp_quat`'s two wrist rolls, the one whose closing axis (tool x) points
    up, or for a vertical bar to the left of the approach: ``max x . (up + 0.3 left)`` with
    ``left = normalize(up x approach)``. A parallel gripper closes alike at either roll, but a
    policy regressing one orientation from demonstrations that mix the two (180 degrees apart
    about the approach) learns their average, the fingers along the bar; a person teleoperating
    keeps one."""
    up = np.array([0.0, 0.0, 1.0])
    left = np.cross(up, approach)
    reference = up + 0.3 * left / np.linalg.norm(left)
    candidates = [handle_grasp_quat(approach, bar, roll_sign) for roll_sign in (1.0, -1.0)]
    return max(candidates, key=lambda q: float(quat_to_matrix(q)[:, 0] @ reference))


def door_plan(env: StepEnv, task: HingedDoorTask, obs: dict[str, Any], rng: np.random.Generator) -> Plan:
    """Keypose to a pre-grasp pose in front of the handle (with the task's ``view_keypose``, first
    to a pose ``VIEW_STANDOFF_M`` behind it), then dense: approach, close, pull along the arc."""
    model, data = env.model, env.data
    bar_center, bar_axis, outward = task.handle_frame_world(model, data)
    half_length = task.geometry.handle_length / 2
    grasp_position = bar_center + rng.uniform(-0.4, 0.4) * (half_length - 0.03) * bar_axis
    grasp_position += rng.uniform(-0.004, 0.004) * outward
    # A slightly tilted approach (up to 5 degrees) into the door, always at one wrist roll.
    tilt_axis = rng.normal(size=3)
    tilt_axis -= (tilt_axis @ outward) * outward
    approach = quat_to_matrix(quat_from_axis_angle(tilt_axis, rng.uniform(0.0, np.deg2rad(5.0)))) @ (-outward)
    grasp_quat = one_roll_handle_grasp_quat(approach, bar_axis)
    grasp_pose = _pose(grasp_position, grasp_quat)
    side = np.cross(outward, bar_axis)
    pre_position = grasp_position - rng.uniform(0.08, 0.16) * approach
    pre_position += rng.uniform(-0.02, 0.02) * side + rng.uniform(-0.02, 0.02) * bar_axis
    goal = KeyposeGoal(_pose(pre_position, grasp_quat), 0.0, grasp_position.copy(), max_step_m=rng.uniform(0.06, 0.10))
    if task.view_keypose:
        # a spawned generator: the rest of the plan draws what it draws without the view keypose
        standoff_m = rng.spawn(1)[0].uniform(*task.VIEW_STANDOFF_M)
        view_pose = _pose(pre_position - standoff_m * approach, grasp_quat)
        obs = yield from execute_keypose(obs, KeyposeGoal(view_pose, 0.0, grasp_position.copy(), goal.max_step_m))
    obs = yield from execute_keypose(obs, goal)

    dense = DenseCommander(obs[ObsKey.EE_POSE_WORLD], rng, noise_m=0.001, noise_rad=0.003)
    approach_speed = rng.uniform(0.015, 0.03)
    final_m, final_speed = 0.0, approach_speed  # the task's slow last stretch, if it has one
    if task.FINAL_APPROACH is not None:
        final_m, final_speed = task.FINAL_APPROACH[0], rng.uniform(*task.FINAL_APPROACH[1])
    while (distance_m := float(np.linalg.norm(dense.pose[:3] - grasp_position))) > 0.003:
        # the fast part ends where the slow stretch begins
        speed = final_speed if distance_m <= final_m else min(approach_speed, max(distance_m - final_m, final_speed))
        obs = yield PlannedAction(dense.toward(grasp_pose, speed), 0.0, DENSE)
    for _ in range(int(rng.integers(1, 3))):
        obs = yield PlannedAction(dense.toward(grasp_pose, final_speed), 0.0, DENSE)
    for _ in range(int(rng.integers(5, 8))):
        obs = yield PlannedAction(dense.hold(), 1.0, DENSE)

    # Pull: rotate the commanded pose about the hinge axis, arc speed v, until the door is open
    # (then FINISH_HOLD_STEPS more pulling steps, so the motion visibly completes before the
    # driver labels terminate) or the commanded angle runs far past it.
    hinge_point, hinge_axis = task.hinge_axis_world(model, data)
    radial = dense.pose[:3] - hinge_point
    radius_m = float(np.linalg.norm(radial - (radial @ hinge_axis) * hinge_axis))
    pull_speed = rng.uniform(0.015, 0.03)
    step_rad = pull_speed / radius_m
    commanded_rad = task.door_angle_rad(model, data)
    while not task.success(model, data):
        if commanded_rad > task.success_angle_rad + 0.4:
            raise ExpertFailure(
                f"pulled to {commanded_rad:.2f} rad but the door is at {task.door_angle_rad(model, data):.2f} rad"
            )
        commanded_rad += step_rad
        obs = yield PlannedAction(dense.rotate_about(hinge_point, hinge_axis, step_rad), 1.0, DENSE)
    for _ in range(FINISH_HOLD_STEPS):
        obs = yield PlannedAction(dense.rotate_about(hinge_point, hinge_axis, step_rad), 1.0, DENSE)


# --------------------------------------------------------------------------- episodes


def expert_plan(env: StepEnv, obs: dict[str, Any], rng: np.random.Generator) -> Plan:
    """The scripted plan for ``env.task``."""
    task = env.task
    if isinstance(task, CubeLiftTask):
        return cube_plan(env, task, obs, rng)
    if isinstance(task, HingedDoorTask):
        return door_plan(env, task, obs, rng)
    raise ValueError(f"no scripted expert for task {task.name!r} ({type(task).__name__})")


def run_expert_episode(
    env: StepEnv,
    seed: int,
    rng: np.random.Generator,
    on_step: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    keep_observations: bool = False,
    plan_fn: Callable[[StepEnv, dict[str, Any], np.random.Generator], Plan] | None = None,
) -> ExpertEpisode:
    """Reset ``env`` with ``seed`` and run the task's scripted expert to the end of its plan
    (+ terminate steps, if the task succeeded), a failure or ``task.max_steps``.

    Every step calls ``on_step(obs, action)`` with the observation at step t and the action
    executed from it: ``{"ee_target_world" (7,), "gripper", "mode", "segment"}`` (only the first
    two go to ``env.step``); a decoupled plan (``plan_fn``, e.g.
    ``expert_decoupled.decoupled_plan``; default :func:`expert_plan`) adds ``base_target`` and
    ``ee_target_base``, which go to ``env.step`` instead of the world target (then the world
    target the step solves for). A segment is a maximal run of one mode, or one keypose.
    ``rng`` draws the expert's variety (not the scene, which ``seed`` fixes).
    """
    obs = env.reset(seed)
    task = env.task
    episode = ExpertEpisode(task=task.name, seed=int(seed))
    plan = (plan_fn or expert_plan)(env, obs, rng)
    last_decoupled: dict[str, np.ndarray] | None = None
    segment = -1
    previous: tuple[str, int | None] | None = None
    keypose_start = 0
    current_goal: KeyposeGoal | None = None
    last_target: np.ndarray | None = None
    last_gripper = 0.0
    success = False
    plan_done = False
    terminate_steps = 0

    def close_keypose(end_step: int) -> None:
        if current_goal is not None:
            episode.keyposes.append(
                KeyposeAnnotation(
                    keypose_start,
                    end_step,
                    current_goal.target_pose_world.copy(),
                    current_goal.gripper,
                    current_goal.salient_point_world.copy(),
                )
            )

    try:
        planned = next(plan)
        for step in range(task.max_steps):
            if plan_done:
                if terminate_steps >= TERMINATE_STEPS:
                    break
                assert last_target is not None
                mode, target, gripper, key = TERMINATE, last_target, last_gripper, (TERMINATE, None)
                decoupled = last_decoupled
                terminate_steps += 1
            else:
                mode, target, gripper = planned.mode, planned.ee_target_world, planned.gripper
                key = (mode, id(planned.keypose) if planned.keypose is not None else None)
                decoupled = None
                if planned.base_target is not None and planned.ee_target_base is not None:
                    decoupled = {"base_target": planned.base_target, "ee_target_base": planned.ee_target_base}
            if key != previous:
                close_keypose(step)
                segment += 1
                previous = key
                keypose_start = step
                current_goal = planned.keypose if mode in (KEYPOSE, BASE_KEYPOSE) else None
            command: dict[str, Any] = {"ee_target_world": np.array(target), "gripper": float(gripper)}
            if decoupled is not None:  # the world target is the one the step will solve for
                target = env.decoupled_target_world(decoupled["base_target"], decoupled["ee_target_base"])
                command = {**{k: np.array(v) for k, v in decoupled.items()}, "gripper": float(gripper)}
            action = {"ee_target_world": np.array(target), "gripper": float(gripper), "mode": mode, "segment": segment}
            if decoupled is not None:
                action.update(base_target=command["base_target"], ee_target_base=command["ee_target_base"])
            if on_step is not None:
                on_step(obs, action)
            if keep_observations:
                episode.observations.append(obs)
            episode.actions.append(action)
            obs, success_now, _, _ = env.step(command)
            last_decoupled = decoupled
            last_target, last_gripper = action["ee_target_world"], action["gripper"]
            success = bool(success_now)
            if not plan_done:
                try:
                    planned = plan.send(obs)
                except StopIteration:
                    plan_done = True
                    if not success:
                        raise ExpertFailure("the plan ended without success") from None
        else:
            if not plan_done:
                raise ExpertFailure(f"no success within the task's {task.max_steps} steps")
        close_keypose(len(episode.actions))
        episode.success = success
    except ExpertFailure as exc:
        close_keypose(len(episode.actions))
        episode.failure = str(exc)
    except StopIteration:  # the plan ended before its first action
        close_keypose(len(episode.actions))
        episode.failure = "the plan ended without success"
    finally:
        plan.close()
    return episode


__all__ = [
    "BASE_KEYPOSE",
    "DENSE",
    "KEYPOSE",
    "TERMINATE",
    "TERMINATE_STEPS",
    "DenseCommander",
    "ExpertEpisode",
    "ExpertFailure",
    "KeyposeAnnotation",
    "KeyposeGoal",
    "PlannedAction",
    "StepEnv",
    "choose_grasp_yaw",
    "cube_plan",
    "door_plan",
    "execute_keypose",
    "expert_plan",
    "grasp_yaw_candidates",
    "handle_grasp_quat",
    "one_roll_handle_grasp_quat",
    "pad_clearance_m",
    "run_expert_episode",
]
