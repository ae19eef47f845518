"""``homer demo``: the three services end to end on the simulated robot.

Starts the WBC, keypoint (``color``) and policy servers on free ports with the shipped policy,
drives the robot to four end-effector targets through the WBC service, runs a short ``homer eval
--remote`` with videos, and stops the services.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import grpc
import mujoco
import numpy as np
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig
from homer.clients.evaluation.results import TABLE_HEADER, write_results
from homer.clients.remote import RemoteConfig
from homer.services.launcher import RunningServices, ServiceFailed, launch_services, service_process
from homer_client.channel import open_channel, token_or_env, wait_for_health
from homer_client.geometry import quat_angle_between, quat_from_axis_angle, quat_multiply
from homer_client.wbc import WbcClient
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.pretrained import DEFAULT_POLICY_DIR
from homer_wbc.robot_model import load_robot_model

SERVER_START_TIMEOUT_S = 90.0


@dataclass(frozen=True)
class DemoConfig:
    """What ``homer demo`` runs: part 1 (WBC targets) and part 2 (a remote evaluation)."""

    steps_per_target: int = field(default=80, metadata=option(metavar="N"))
    """control steps (0.1 s each) allowed per target"""
    no_server: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """part 1 only, against the WBC server already running at HOST:PORT"""
    token: str | None = field(default=None, metadata=option(metavar="TOKEN"))
    """bearer token for the servers (default: $HOMER_TOKEN if set)"""
    position_tolerance_m: float = field(default=0.002, metadata=option(metavar="M"))
    """a target is reached within this distance, in simulation"""
    orientation_tolerance_rad: float = field(default=0.02, metadata=option(metavar="RAD"))
    """... and within this rotation angle"""
    wbc_only: bool = False
    """only part 1: the WBC service and the four targets"""
    policy: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """run folder with keypose/ and dense/ (default: the shipped one)"""
    task: str = field(default="cube_distractor", metadata=option(metavar="TASK"))
    """task of part 2"""
    episodes: int = field(default=3, metadata=option(metavar="N"))
    """episodes of part 2"""
    max_steps: int | None = field(default=None, metadata=option(metavar="N"))
    """cap each episode at N steps"""
    out: Path = field(default=Path("out/demo"), metadata=option(metavar="DIR"))
    """folder for results.json and the videos"""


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
    """The four demo targets relative to the start pose ``p0, R0`` of ``pinch_site`` (world frame).

    ``ahead``: ``p0 + (1.5, 0, 0)``, beyond the arm's reach, so the base must drive; ``arm only``:
    10 cm left and 15 cm lower, with the base held still; ``rotated``: there, turned 45 deg about
    world z and tilted 20 deg about world y; ``home``: back to ``p0, R0``.
    """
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


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the services end to end: WBC targets, then a short remote evaluation with videos",
        description="Start the three services, drive the simulated robot to four targets through the WBC "
        "service, then evaluate the shipped policy through all three.",
        usage="homer demo [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, DemoConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(DemoConfig, args)))


def run(config: DemoConfig) -> int:
    """0 when every target converged and the evaluation ran, 1 when a server failed (did not start,
    died, or did not stop cleanly), 2 when a target was not reached within ``steps_per_target``."""
    if config.steps_per_target < 1:
        print("homer demo: --steps-per-target must be >= 1", file=sys.stderr)
        return 2
    token = token_or_env(config.token)

    def drive(address: str) -> int:
        reports = drive_to_targets(
            address, token, config.steps_per_target, config.position_tolerance_m, config.orientation_tolerance_rad
        )
        for index, report in enumerate(reports, start=1):
            print(f"target {index}/{len(reports)} {report.line()}", flush=True)
        reached = sum(r.converged for r in reports)
        print(f"{reached}/{len(reports)} targets reached", flush=True)
        return 0 if reached == len(reports) else 2

    try:
        if config.no_server:
            print(f"using the WBC server at {config.no_server}", flush=True)
            return drive(config.no_server)
        if config.wbc_only:
            with service_process("wbc", (), token=token) as wbc:
                print(f"started the WBC server on {wbc.address}", flush=True)
                code = drive(wbc.address)
            print("stopped the WBC server", flush=True)
            return code
        policy = str(config.policy or DEFAULT_POLICY_DIR)
        with launch_services(["--policy", policy], ["--backend", "color"], token=token) as services:
            for name, process in services.processes.items():
                print(f"started the {name} server on {process.address}", flush=True)
            code = drive(services.address("wbc"))
            code = max(code, evaluate_remotely(services, replace(config, token=token)))
        print("stopped the services", flush=True)
        return code
    except ServiceFailed as exc:
        print(f"homer demo: {exc}", file=sys.stderr)
        return 1
    except (grpc.RpcError, TimeoutError) as exc:
        details = exc.details() if isinstance(exc, grpc.RpcError) else str(exc)  # type: ignore[attr-defined]
        print(f"homer demo: a server failed: {details}", file=sys.stderr)
        return 1


def remote_eval_config(services: RunningServices, config: DemoConfig) -> EvalConfig:
    """Part 2 as an evaluation: ``config.task`` through the running services, a video per episode."""
    return EvalConfig(
        task=config.task,
        episodes=config.episodes,
        max_steps=config.max_steps or None,
        video_dir=Path(config.out) / "videos",
        remote=RemoteConfig(
            remote=True,
            wbc=services.address("wbc"),
            policy_server=services.address("policy"),
            keypoints=services.address("keypoints"),
            token=config.token,
        ),
    )


def evaluate_remotely(services: RunningServices, config: DemoConfig) -> int:
    """Part 2: ``homer eval --remote`` on ``config.task`` through the running services, with videos."""
    summaries = evaluate(remote_eval_config(services, config))
    results = write_results(summaries, config.out)
    print(TABLE_HEADER)
    for summary in summaries:
        print(summary.table_row())
    for result in summaries[0].results:
        print(
            f"seed {result.seed}: {'success' if result.success else 'failure'} in {result.steps} steps; video {result.video}"
        )
    print(f"results in {results}", flush=True)
    return 0
