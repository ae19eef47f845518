"""``homer demo``: the README's main job — the three services end to end on the simulated robot.

What it does:

1. starts the WBC, keypoint (``color`` backend) and policy servers as local processes on free
   127.0.0.1 ports (``homer up``'s launcher) with the embedded default policy, a HoMeR-Cond
   keypose + dense checkpoint this project trained itself with its ``cpu`` preset
   (``homer_policy/pretrained/cube_cond_cpu``, whose README has the commands that made it);
2. part 1, the controller: loads the robot model in MuJoCo and, for each of four targets, runs
   the 10 Hz loop — read ``q`` -> ``Solve`` over gRPC -> set the joint actuators -> 0.1 s of 2 ms
   physics steps — until the end-effector error *measured in the simulation* is within the
   tolerances or the step cap; prints steps, errors, base displacement;
3. part 2, the policy: ``homer eval --remote`` on ``--task`` (``cube_distractor``): the keypoint
   server points at "green cube", the policy server answers keyposes and dense chunks, the WBC
   service turns targets into joint commands; prints the success table and writes a video per
   episode and ``results.json`` under ``--out``;
4. stops the services (SIGTERM) and checks they exited cleanly.

``--wbc-only`` runs part 1 alone (only the WBC server); ``--no-server ADDRESS`` runs part 1
against a WBC server that is already running.

Targets (world frame, relative to the start pose ``p0, R0`` of ``pinch_site``):
``ahead``: ``p0 + (1.5, 0, 0)`` -- beyond the arm's reach, so the base must drive;
``arm only``: 10 cm left and 15 cm lower than ``ahead``, with the base held still;
``rotated``: at the same place, turned 45 deg about world z and tilted 20 deg about world y;
``home``: back to ``p0, R0`` (the base drives back).

Exit code: 0 when every target converged and the evaluation ran, 1 when a server failed (did
not start, died, or did not stop cleanly), 2 when a target was not reached within
``--steps-per-target``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from homer_client.channel import token_or_env

DEFAULT_STEPS_PER_TARGET = 80

SERVER_START_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class Target:
    """One end-effector goal in the world frame; quaternion (w, x, y, z)."""

    name: str
    position: np.ndarray
    quaternion: np.ndarray
    mode: str


@dataclass(frozen=True)
class TargetReport:
    """What driving to one target did, measured in the simulation."""

    name: str
    mode: str
    steps: int
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    base_displacement_m: float
    mean_solve_time_ms: float

    def line(self) -> str:
        outcome = f"converged in {self.steps} steps" if self.converged else f"NOT converged after {self.steps} steps"
        return (
            f"{self.name:<9} ({self.mode:<10}) {outcome}; error {self.position_error_m * 1e3:.1f} mm / "
            f"{np.rad2deg(self.orientation_error_rad):.2f} deg; base moved {self.base_displacement_m:.3f} m; "
            f"solve {self.mean_solve_time_ms:.1f} ms mean"
        )


def demo_targets(start_position: np.ndarray, start_quaternion: np.ndarray) -> list[Target]:
    """The four demo targets relative to the start pose (see the module docstring)."""
    from homer_client.geometry import quat_from_axis_angle, quat_multiply

    ahead = start_position + np.array([1.5, 0.0, 0.0])
    lowered = ahead + np.array([0.0, 0.10, -0.15])
    turn = quat_multiply(
        quat_from_axis_angle([0, 0, 1], np.deg2rad(45.0)), quat_from_axis_angle([0, 1, 0], np.deg2rad(20.0))
    )
    return [
        Target("ahead", ahead, start_quaternion, "whole_body"),
        Target("arm only", lowered, start_quaternion, "arm_only"),
        Target("rotated", lowered, quat_multiply(turn, start_quaternion), "whole_body"),
        Target("home", start_position, start_quaternion, "whole_body"),
    ]


# --------------------------------------------------------------------------- the control loop


def drive_to_targets(
    address: str,
    token: str | None,
    steps_per_target: int,
    position_tolerance_m: float,
    orientation_tolerance_rad: float,
) -> list[TargetReport]:
    """Connect to the WBC at ``address`` and drive the simulated robot through ``demo_targets``."""
    import mujoco
    from homer_client.channel import open_channel, wait_for_health
    from homer_client.geometry import quat_angle_between
    from homer_client.wbc import WbcClient
    from tqdm import tqdm

    from homer_wbc.robot_model import load_robot_model

    health_channel = open_channel(address, token=token)
    try:
        wait_for_health(health_channel, timeout_s=SERVER_START_TIMEOUT_S)
    finally:
        health_channel.close()

    model = load_robot_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("retract").id)
    mujoco.mj_forward(model, data)

    with WbcClient(address, token=token) as wbc:
        info = wbc.info()
        qpos_index = np.array([model.jnt_qposadr[model.joint(name).id] for name in info.joint_names])
        actuator_index = np.array([model.actuator(name).id for name in info.joint_names])
        site_id = model.site(info.ee_site).id
        physics_steps = max(1, round(info.dt / model.opt.timestep))

        def ee_pose() -> tuple[np.ndarray, np.ndarray]:
            quaternion = np.empty(4)
            mujoco.mju_mat2Quat(quaternion, data.site_xmat[site_id])
            return data.site_xpos[site_id].copy(), quaternion

        reports = []
        for target in demo_targets(*ee_pose()):
            base_start = data.qpos[qpos_index[:2]].copy()
            solve_times_ms: list[float] = []
            converged = False
            steps = 0
            for steps in tqdm(range(1, steps_per_target + 1), desc=target.name, leave=False, disable=None):  # noqa: B007 (read after the loop)
                q = data.qpos[qpos_index].copy()
                solution = wbc.solve(q, target.position, target.quaternion, mode=target.mode)
                solve_times_ms.append(solution.solve_time_ms)
                data.ctrl[actuator_index] = solution.q_command
                mujoco.mj_step(model, data, nstep=physics_steps)
                position, quaternion = ee_pose()
                position_error_m = float(np.linalg.norm(position - target.position))
                orientation_error_rad = quat_angle_between(quaternion, target.quaternion)
                if position_error_m <= position_tolerance_m and orientation_error_rad <= orientation_tolerance_rad:
                    converged = True
                    break
            reports.append(
                TargetReport(
                    name=target.name,
                    mode=target.mode,
                    steps=steps,
                    converged=converged,
                    position_error_m=position_error_m,
                    orientation_error_rad=orientation_error_rad,
                    base_displacement_m=float(np.linalg.norm(data.qpos[qpos_index[:2]] - base_start)),
                    mean_solve_time_ms=float(np.mean(solve_times_ms)),
                )
            )
    return reports


# --------------------------------------------------------------------------- command line


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the services end to end: WBC targets, then a short remote evaluation with videos",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--steps-per-target",
        type=int,
        default=DEFAULT_STEPS_PER_TARGET,
        help="control steps (0.1 s each) allowed per target (default: %(default)d)",
    )
    parser.add_argument(
        "--no-server",
        metavar="ADDRESS",
        default=None,
        help="part 1 only, against the WBC server already running at HOST:PORT",
    )
    parser.add_argument(
        "--token",
        default=token_or_env(None),
        help="bearer token for the server (default: $HOMER_TOKEN if set)",
    )
    parser.add_argument(
        "--position-tolerance-m",
        type=float,
        default=0.002,
        help="a target counts as reached within this distance, in simulation (default: %(default)g m)",
    )
    parser.add_argument(
        "--orientation-tolerance-rad",
        type=float,
        default=0.02,
        help="... and within this rotation angle (default: %(default)g rad)",
    )
    parser.add_argument("--wbc-only", action="store_true", help="only part 1: the WBC service and the four targets")
    parser.add_argument(
        "--policy", default=None, help="run folder with keypose/ and dense/ (default: the embedded cpu checkpoint)"
    )
    parser.add_argument("--task", default="cube_distractor", help="task of part 2 (default: cube_distractor)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes of part 2 (default: 3)")
    parser.add_argument("--max-steps", type=int, default=None, help="cap each episode at N steps")
    parser.add_argument("--out", default="out/demo", help="folder for results.json and the videos (default: out/demo)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.steps_per_target < 1:
        print("homer demo: --steps-per-target must be >= 1", file=sys.stderr)
        return 2
    import grpc
    from homer.services.launcher import ServiceFailed, launch_services, service_process

    def drive(address: str) -> int:
        reports = drive_to_targets(
            address, args.token, args.steps_per_target, args.position_tolerance_m, args.orientation_tolerance_rad
        )
        for index, report in enumerate(reports, start=1):
            print(f"target {index}/{len(reports)} {report.line()}", flush=True)
        reached = sum(r.converged for r in reports)
        print(f"{reached}/{len(reports)} targets reached", flush=True)
        return 0 if reached == len(reports) else 2

    try:
        if args.no_server:
            print(f"using the WBC server at {args.no_server}", flush=True)
            return drive(args.no_server)
        if args.wbc_only:
            with service_process("wbc", (), token=args.token) as wbc:
                print(f"started the WBC server on {wbc.address}", flush=True)
                code = drive(wbc.address)
            print("stopped the WBC server", flush=True)
            return code
        from homer_policy.pretrained import DEFAULT_POLICY_DIR

        policy = args.policy or str(DEFAULT_POLICY_DIR)
        with launch_services(["--policy", policy], ["--backend", "color"], token=args.token) as services:
            for name, process in services.processes.items():
                print(f"started the {name} server on {process.address}", flush=True)
            code = drive(services.address("wbc"))
            code = max(code, evaluate_remotely(services, policy, args))
        print("stopped the services", flush=True)
        return code
    except ServiceFailed as exc:
        print(f"homer demo: {exc}", file=sys.stderr)
        return 1
    except (grpc.RpcError, TimeoutError) as exc:
        details = exc.details() if isinstance(exc, grpc.RpcError) else str(exc)  # type: ignore[attr-defined]
        print(f"homer demo: a server failed: {details}", file=sys.stderr)
        return 1


def evaluate_remotely(services, policy: str, args: argparse.Namespace) -> int:
    """Part 2: ``homer eval --remote`` on ``args.task`` through the running services, with videos."""
    from homer.clients.evaluate import TABLE_HEADER, add_eval_arguments, evaluate, write_results

    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    argv = [
        "--task",
        args.task,
        "--episodes",
        str(args.episodes),
        "--remote",
        "--wbc",
        services.address("wbc"),
        "--policy-server",
        services.address("policy"),
        "--keypoints",
        services.address("keypoints"),
        "--video-dir",
        str(Path(args.out) / "videos"),
    ]
    if args.token:
        argv += ["--token", args.token]
    if args.max_steps:
        argv += ["--max-steps", str(args.max_steps)]
    summaries = evaluate(parser.parse_args(argv))
    results = write_results(summaries, args.out)
    print(TABLE_HEADER)
    for summary in summaries:
        print(summary.table_row())
    for result in summaries[0].results:
        print(
            f"seed {result.seed}: {'success' if result.success else 'failure'} in {result.steps} steps; video {result.video}"
        )
    print(f"results in {results}", flush=True)
    return 0
