"""``homer bench sim``: control steps per second of the full simulated step, and where the time goes.

The full step is ``HomerEnv.step`` on a scripted end-effector circle; physics alone and one camera's
render, timed in the same run, are the references to compare across machines. No torch.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from dataclasses import dataclass, field

# Offscreen rendering needs EGL on headless machines; MuJoCo reads this when it is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option

GOAL_STEPS_PER_S = 20.0


def _image_size(text: str) -> tuple[int, int]:
    """``HxW`` (e.g. ``480x640``) or one number for a square image."""
    parts = text.lower().split("x")
    try:
        sizes = [int(part) for part in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be HxW or N, got {text!r}") from None
    if len(sizes) == 1:
        sizes = sizes * 2
    if len(sizes) != 2 or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"image size must be HxW or N with positive sizes, got {text!r}")
    return sizes[0], sizes[1]


@dataclass(frozen=True)
class SimBenchConfig:
    """What ``homer bench sim`` times."""

    steps: int = 200
    """timed control steps"""
    image_size: tuple[int, int] = field(default=(128, 128), metadata=option(parse=_image_size, metavar="HxW"))
    """camera images, HxW or N (default 128x128)"""
    task: str = "cube"
    """task name from homer.clients.sim.tasks"""
    seed: int = 0
    """scene seed"""
    warmup: int = 5
    """untimed control steps first"""
    cores: int = 1
    """pin the process to this many CPU cores (0 leaves affinity alone)"""


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "sim",
        help="control steps per second of the simulated env (physics + WBC + cameras + point cloud; prints JSON)",
        description="Time the full simulated control step (WBC, physics, three cameras, point cloud) and its "
        "parts against physics alone and one camera render; prints one JSON object.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, SimBenchConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(SimBenchConfig, args)))


def _pin_cores(cores: int) -> list[int] | None:
    if cores < 0:
        raise ValueError(f"--cores must be >= 0, got {cores}")
    if cores == 0 or not hasattr(os, "sched_setaffinity"):
        return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    chosen = sorted(os.sched_getaffinity(0))[:cores]
    os.sched_setaffinity(0, chosen)
    os.environ.setdefault("LP_NUM_THREADS", str(len(chosen)))  # llvmpipe reads it at its first GL context
    return chosen


def _scripted_action(step: int, orientation: np.ndarray) -> dict:
    angle = 2.0 * math.pi * step / 40.0
    position = np.array([0.65 + 0.25 * math.cos(angle), 0.25 * math.sin(angle), 0.25 + 0.05 * math.sin(2 * angle)])
    return {"ee_target_world": np.concatenate([position, orientation]), "gripper": float((step // 20) % 2)}


def run(config: SimBenchConfig) -> int:
    """Time ``config``'s steps and print the JSON result."""
    if config.steps < 1 or config.warmup < 0:
        raise SystemExit("homer bench sim: --steps must be >= 1 and --warmup >= 0")
    cores = _pin_cores(config.cores)
    # After pinning: llvmpipe reads LP_NUM_THREADS at its first GL context (and the simulator costs
    # every ``homer`` command about 0.5 s to import).
    from homer.clients.sim.env import EnvConfig, HomerEnv

    height, width = config.image_size
    env = HomerEnv(config.task, EnvConfig(image_size=(height, width)))
    reset_start = time.perf_counter()
    env.reset(config.seed)
    reset_s = time.perf_counter() - reset_start
    gripper_down = np.array([0.0, 1.0, 0.0, 0.0])
    for step in range(config.warmup):
        env.step(_scripted_action(step, gripper_down))

    parts = {"wbc_s": 0.0, "physics_s": 0.0, "render_s": 0.0, "point_cloud_s": 0.0}
    iterations, cloud_sizes = [], []
    start = time.perf_counter()
    for step in range(config.warmup, config.warmup + config.steps):
        _, _, _, info = env.step(_scripted_action(step, gripper_down))
        for key in parts:
            parts[key] += info["timing"][key]
        iterations.append(info["wbc"]["iterations"])
        cloud_sizes.append(info["point_cloud_size"])
    total_s = time.perf_counter() - start

    # Reference 1: physics only, from a copy of the final state, same control period.
    model = env.model
    data = mujoco.MjData(model)
    mujoco.mj_copyData(data, model, env.data)
    substeps = env.config.physics_steps_per_control
    physics_start = time.perf_counter()
    for _ in range(config.steps):
        for _ in range(substeps):
            mujoco.mj_step(model, data)
    physics_only_s = time.perf_counter() - physics_start
    # Reference 2: one colour render of one camera at the same size.
    renders = max(20, config.steps // 2)
    render_start = time.perf_counter()
    for _ in range(renders):
        env.render_frame("base1", (height, width))
    one_render_s = (time.perf_counter() - render_start) / renders
    env.close()

    steps_per_s = config.steps / total_s
    physics_only_per_s = config.steps / physics_only_s
    shares = {key.removesuffix("_s"): value / total_s for key, value in parts.items()}
    shares["other"] = max(0.0, 1.0 - sum(shares.values()))
    result = {
        "bench": "sim",
        "task": config.task,
        "image_size": [height, width],
        "steps": config.steps,
        "control_steps_per_s": round(steps_per_s, 2),
        "ms_per_step": round(1e3 * total_s / config.steps, 3),
        "share": {key: round(value, 4) for key, value in shares.items()},
        "ms_per_step_by_part": {
            key.removesuffix("_s"): round(1e3 * value / config.steps, 3) for key, value in parts.items()
        },
        "wbc_iterations_mean": round(float(np.mean(iterations)), 2),
        "point_cloud_points_before_sampling_mean": round(float(np.mean(cloud_sizes)), 1),
        "reset_s": round(reset_s, 3),
        "reference": {
            "physics_only_control_steps_per_s": round(physics_only_per_s, 2),
            "one_camera_rgb_renders_per_s": round(1.0 / one_render_s, 2),
        },
        "ratio": {
            "full_step_vs_physics_only": round(physics_only_per_s / steps_per_s, 2),
            "full_step_vs_one_rgb_render": round(total_s / config.steps / one_render_s, 2),
        },
        "goal_control_steps_per_s": GOAL_STEPS_PER_S,
        "meets_goal": steps_per_s >= GOAL_STEPS_PER_S,
        "cpu_cores": cores,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }
    print(json.dumps(result))
    return 0
