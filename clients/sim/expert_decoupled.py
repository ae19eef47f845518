"""The scripted experts' decoupled (base + arm) form, as a person teleoperating TidyBot++ in base +
arm mode would demonstrate: drive the base to a pre-manipulation pose with the arm held still on
it (a ``base_keypose`` segment), then move the arm with the base still.

The plan is the whole-body expert's (:func:`homer.clients.sim.expert.expert_plan`) with the same
draws from the episode's generator; each of its world-frame targets ``T_world`` becomes the
base-frame target ``inv(world_from_base_goal) @ T_world`` of the parked base. The parked pose
puts the plan's first keypose (the pre-grasp) ``STANDOFF_M`` straight ahead of the base, at the
height it has: facing a door (along the door's inward normal) or, for an object on the floor,
turned toward it from where the robot starts; then moved by a draw of ``PARKING_SPREAD``, as a
person never parks twice alike (with one parking pose, every dense segment starts from nearly one
view of the object in the base's cameras, which teaches a dense policy a fixed sequence rather
than where the object is).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
from homer.clients.sim.expert import (
    BASE_KEYPOSE,
    ExpertFailure,
    KeyposeGoal,
    Plan,
    PlannedAction,
    StepEnv,
    expert_plan,
)
from homer.clients.sim.tasks import HingedDoorTask, Task
from homer_client.geometry import pose_from_planar_frame, pose_in_planar_frame
from homer_client.vocabulary import ObsKey

from homer_wbc.interpolation import base_step_toward, planar_pose_reached

BASE_STEP_LIMIT = 120  # control steps the base may take to park before the expert gives up
BASE_REACHED_M = 0.01  # the base is parked within this distance ...
BASE_REACHED_RAD = math.radians(2.0)  # ... and this heading of its goal
STANDOFF_M = {"door": 0.62, "floor": 0.48}  # base centre to the pre-grasp point, along the heading
STANDOFF_CHANGES_M = (0.0, 0.08, -0.08)  # what a collector tries, in order, where the arm alone falls short
# Half-widths of the uniform draws added to the parking pose: along the heading (m), across it (m),
# and to the heading (rad).
PARKING_SPREAD = (0.05, 0.05, math.radians(5.0))


def parking_offset(rng: np.random.Generator) -> np.ndarray:
    """A draw ``(along_m, across_m, heading_rad)`` within ``PARKING_SPREAD``."""
    spread = np.asarray(PARKING_SPREAD)
    return rng.uniform(-spread, spread)


def pre_manipulation_base_pose(
    task: Task,
    env: StepEnv,
    base_now: np.ndarray,
    pre_grasp_world: np.ndarray,
    standoff_change_m: float = 0.0,
    offset: np.ndarray | None = None,
) -> np.ndarray:
    """Where the base parks: ``(x, y, theta)`` with the pre-grasp point ``STANDOFF_M`` (plus
    ``standoff_change_m``) ahead, then moved by ``offset`` (:func:`parking_offset`; none: not).

    Heading: into a hinged door (minus its outward normal), else from ``base_now`` toward the point.
    The offset moves the base ``along_m`` back along that heading and ``across_m`` to its left,
    and turns it by ``heading_rad``."""
    point = np.asarray(pre_grasp_world[:2], np.float64)
    if isinstance(task, HingedDoorTask):
        _, _, outward = task.handle_frame_world(env.model, env.data)
        heading = math.atan2(-outward[1], -outward[0])
        standoff = STANDOFF_M["door"]
    else:
        heading = math.atan2(point[1] - base_now[1], point[0] - base_now[0])
        standoff = STANDOFF_M["floor"]
    along_m, across_m, turn_rad = (0.0, 0.0, 0.0) if offset is None else (float(v) for v in offset)
    ahead = np.array([math.cos(heading), math.sin(heading)])
    left = np.array([-ahead[1], ahead[0]])
    position = point - (standoff + standoff_change_m + along_m) * ahead + across_m * left
    return np.array([*position, heading + turn_rad])


def decoupled_plan(env: StepEnv, obs: dict[str, Any], rng: np.random.Generator, standoff_change_m: float = 0.0) -> Plan:
    """The task's plan in decoupled form: a base keypose (the base target stepping toward the
    parking pose at the base's velocity limit), then the whole-body plan's targets for the arm
    alone, in the parked base's frame (every action carries ``base_target`` and
    ``ee_target_base``). ``standoff_change_m`` parks that much further back (negative: closer).
    The parking offset comes from a generator spawned from ``rng``, which leaves the plan's draws
    those of the whole-body plan."""
    offset = parking_offset(rng.spawn(1)[0])
    plan = expert_plan(env, obs, rng)
    try:
        first = next(plan)
        if first.keypose is None:
            raise ExpertFailure("the plan does not start with a keypose to park the base for")
        base_goal = pre_manipulation_base_pose(
            env.task, env, np.asarray(obs[ObsKey.BASE_POSE]), first.keypose.target_pose_world, standoff_change_m, offset
        )
        held_base = np.asarray(obs[ObsKey.EE_POSE_BASE], np.float64).copy()  # the arm rides the base
        arrival_world = pose_from_planar_frame(base_goal, held_base)
        goal = KeyposeGoal(arrival_world, 0.0, first.keypose.salient_point_world.copy(), max_step_m=0.0)
        # The base target advances at the base's velocity limit, as a teleoperator's joystick
        # does, so that each step's command is one control period's move (what DP (B+A) learns).
        max_step = np.asarray(env.config.wbc.base_velocity_limit) / env.config.control_hz
        commanded = np.asarray(obs[ObsKey.BASE_POSE], np.float64).copy()
        steps = 0
        while not planar_pose_reached(np.asarray(obs[ObsKey.BASE_POSE]), base_goal, BASE_REACHED_M, BASE_REACHED_RAD):
            if steps >= BASE_STEP_LIMIT:
                error_m = float(np.linalg.norm(np.asarray(obs[ObsKey.BASE_POSE])[:2] - base_goal[:2]))
                raise ExpertFailure(f"the base did not park in {BASE_STEP_LIMIT} steps ({error_m:.3f} m away)")
            commanded = base_step_toward(commanded, base_goal, max_step)
            obs = yield PlannedAction(
                arrival_world, 0.0, BASE_KEYPOSE, goal, base_target=commanded.copy(), ee_target_base=held_base
            )
            steps += 1
        planned = plan.send(obs)  # the plan's keypose interpolation goes on from the pose reached
        while True:
            in_base = pose_in_planar_frame(base_goal, planned.ee_target_world)
            obs = yield replace(planned, base_target=base_goal.copy(), ee_target_base=in_base)
            planned = plan.send(obs)
    except StopIteration:
        return
    finally:
        plan.close()
