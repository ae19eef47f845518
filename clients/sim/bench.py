"""``homer bench sim``: control steps per second of the full simulated step, and where time goes.

The full step is ``HomerEnv.step``: whole-body IK, 50 physics steps of 2 ms, three cameras
rendered (colour + depth) and the fused, cropped, farthest-point-sampled point cloud. The
robot follows a scripted end-effector path (a 25 cm circle in front of the robot, gripper
toggling every 20 steps), so the IK and the base keep working. Shares of the step come from the
env's own per-step timings (``info["timing"]``).

References measured in the same run, so that numbers compare across noisy machines through
their ratios: physics alone (the same 50 ``mj_step`` per control step on a copy of the state)
and one camera's colour render at the same size.

By default the process is pinned to one CPU core (and Mesa's llvmpipe rasteriser to one
thread), the set-up of the 20 steps/s goal; ``--cores 0`` leaves affinity alone. No torch.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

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


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "sim",
        help="control steps per second of the simulated env (physics + WBC + cameras + point cloud; prints JSON)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--steps", type=int, default=200, help="timed control steps (default 200)")
    parser.add_argument(
        "--image-size", type=_image_size, default=(128, 128), help="camera images, HxW or N (default 128x128)"
    )
    parser.add_argument("--task", default="cube", help="task name from homer.clients.sim.tasks (default cube)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed control steps first (default 5)")
    parser.add_argument(
        "--cores",
        type=int,
        default=1,
        help="pin the process to this many CPU cores (default 1; 0 leaves affinity alone)",
    )
    parser.set_defaults(func=run)


def _pin_cores(cores: int) -> list[int] | None:
    if cores < 0:
        raise ValueError(f"--cores must be >= 0, got {cores}")
    if cores == 0 or not hasattr(os, "sched_setaffinity"):
        return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    chosen = sorted(os.sched_getaffinity(0))[:cores]
    os.sched_setaffinity(0, chosen)
    os.environ.setdefault("LP_NUM_THREADS", str(len(chosen)))  # llvmpipe reads it at its first GL context
    return chosen


def _scripted_action(step: int, orientation: object) -> dict:
    import numpy as np

    angle = 2.0 * math.pi * step / 40.0
    position = np.array([0.65 + 0.25 * math.cos(angle), 0.25 * math.sin(angle), 0.25 + 0.05 * math.sin(2 * angle)])
    return {"ee_target_world": np.concatenate([position, orientation]), "gripper": float((step // 20) % 2)}


def run(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.warmup < 0:
        raise SystemExit("homer bench sim: --steps must be >= 1 and --warmup >= 0")
    cores = _pin_cores(args.cores)

    import mujoco
    import numpy as np
    from homer.clients.sim.env import EnvConfig, HomerEnv

    height, width = args.image_size
    env = HomerEnv(args.task, EnvConfig(image_size=(height, width)))
    reset_start = time.perf_counter()
    env.reset(args.seed)
    reset_s = time.perf_counter() - reset_start
    gripper_down = np.array([0.0, 1.0, 0.0, 0.0])
    for step in range(args.warmup):
        env.step(_scripted_action(step, gripper_down))

    parts = {"wbc_s": 0.0, "physics_s": 0.0, "render_s": 0.0, "point_cloud_s": 0.0}
    iterations, cloud_sizes = [], []
    start = time.perf_counter()
    for step in range(args.warmup, args.warmup + args.steps):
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
    for _ in range(args.steps):
        for _ in range(substeps):
            mujoco.mj_step(model, data)
    physics_only_s = time.perf_counter() - physics_start
    # Reference 2: one colour render of one camera at the same size.
    renders = max(20, args.steps // 2)
    render_start = time.perf_counter()
    for _ in range(renders):
        env.render_frame("base1", (height, width))
    one_render_s = (time.perf_counter() - render_start) / renders
    env.close()

    steps_per_s = args.steps / total_s
    physics_only_per_s = args.steps / physics_only_s
    shares = {key.removesuffix("_s"): value / total_s for key, value in parts.items()}
    shares["other"] = max(0.0, 1.0 - sum(shares.values()))
    result = {
        "bench": "sim",
        "task": args.task,
        "image_size": [height, width],
        "steps": args.steps,
        "control_steps_per_s": round(steps_per_s, 2),
        "ms_per_step": round(1e3 * total_s / args.steps, 3),
        "share": {key: round(value, 4) for key, value in shares.items()},
        "ms_per_step_by_part": {
            key.removesuffix("_s"): round(1e3 * value / args.steps, 3) for key, value in parts.items()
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
            "full_step_vs_one_rgb_render": round(total_s / args.steps / one_render_s, 2),
        },
        "goal_control_steps_per_s": GOAL_STEPS_PER_S,
        "meets_goal": steps_per_s >= GOAL_STEPS_PER_S,
        "cpu_cores": cores,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
    }
    print(json.dumps(result))
    return 0
