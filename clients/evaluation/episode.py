"""One roll-out of an agent in the simulator, optionally recorded as a video."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from homer.clients.evaluation.handoff import Handoff, expert_to_dense
from homer.clients.evaluation.results import EpisodeResult
from homer.clients.sim.video import compose_frame, default_font, open_video
from homer_client.vocabulary import ObsKey

from homer_policy.decoupled_agent import DecoupledAgent


def run_episode(
    env: Any,
    agent: Any,
    seed: int,
    on_reset: Callable[[int], None] | None = None,
    video_path: str | None = None,
    video_cameras: tuple[str, ...] = ("base1", "wrist"),
    max_steps: int | None = None,
    handoff: Handoff = "policy",
) -> EpisodeResult:
    """One roll-out of ``agent`` in ``env`` from ``seed`` until success, terminate or the step cap;
    with ``handoff="expert"`` the task's expert drives it up to its first dense step
    (:mod:`homer.clients.evaluation.handoff`), and the step cap counts its steps too."""
    obs = env.reset(seed)
    agent.reset()
    if on_reset is not None:
        on_reset(seed)
    start = time.perf_counter()
    success, steps, terminated = False, 0, False
    step_cap = env.task.max_steps if max_steps is None else min(max_steps, env.task.max_steps)
    writer = open_video(video_path, fps=10.0) if video_path else None
    font = default_font(1) if writer else None

    def record(obs: dict, step: int, mode: str) -> None:
        if writer is not None:
            views = [obs["rgb"][cam] for cam in video_cameras]
            caption = f"seed {seed} step {step:3d}"
            writer.append_data(compose_frame(views, caption, mode, float(obs["gripper_opening"]), 1, font))

    expert_steps, ended = 0, False
    dense_start_offset_m: float | None = None
    grasp_offset_target_m: list[float] | None = None
    try:
        if handoff == "expert":
            decoupled = isinstance(agent, DecoupledAgent)
            obs, expert_steps, success, ended = expert_to_dense(
                env, obs, seed, decoupled, step_cap, lambda o, step: record(o, step, "expert")
            )
            steps = expert_steps
            if not ended:
                agent.take_over_dense(obs)
        while steps < step_cap and not ended:
            action, info = agent.act(obs)
            record(obs, steps, info.mode)
            if action is None:
                terminated = True
                break
            if dense_start_offset_m is None and info.mode == "dense":
                target_xy = env.task.target_point_world(env.model, env.data)[:2]
                dense_start_offset_m = float(np.hypot(*(np.asarray(obs[ObsKey.EE_POSE_WORLD][:2]) - target_xy)))
            action = dict(action, gripper=float(np.clip(action["gripper"], 0.0, 1.0)))
            if grasp_offset_target_m is None and action["gripper"] > 0.5:
                grasp_offset_target_m = grasp_offset(env, obs)
            obs, success, done, _ = env.step(action)
            steps += 1
            if success or done:
                break
    finally:
        if writer is not None:
            writer.close()
    target = env.task.target_point_world(env.model, env.data)
    return EpisodeResult(
        seed=seed,
        success=bool(success),
        steps=steps,
        terminated_by_policy=terminated,
        decisions=len(agent.decisions),
        salient_points=[
            [float(x) for x in d["salient_point"]] for d in agent.decisions if d.get("salient_point") is not None
        ],
        target_point_world=[float(x) for x in target],
        final_ee_pose_world=[float(x) for x in obs[ObsKey.EE_POSE_WORLD]],
        dense_start_offset_m=dense_start_offset_m,
        grasp_offset_target_m=grasp_offset_target_m,
        regrasps=int(getattr(agent, "regrasps", 0)),
        expert_steps=expert_steps,
        scene=env.task.describe(),
        wall_s=time.perf_counter() - start,
        video=video_path or "",
    )


def grasp_offset(env: Any, obs: dict) -> list[float]:
    """The end effector's offset (m) from the task's target point along its target axes:
    ``axes^T (p_ee - p_target)``, everything in the world frame."""
    target = env.task.target_point_world(env.model, env.data)
    axes_world = env.task.target_axes_world(env.model, env.data)
    offset = axes_world.T @ (np.asarray(obs[ObsKey.EE_POSE_WORLD][:3], np.float64) - target)
    return [float(x) for x in offset]
