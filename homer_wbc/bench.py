"""``homer bench wbc``: the controller's fast path against the plain ``mink.solve_ik`` loop.

Both solve the same seeded, reachable problems, timed alternately target by target; the JSON gives
per solver, with and without collision avoidance, p50 / p95 µs per solve, their ratio and the
largest difference between solutions (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pathlib
import pstats
import sys
import time
from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np
from mink.exceptions import NoSolutionFound
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args
from homer_wbc.config import WbcConfig
from homer_wbc.controller import WholeBodyController
from homer_wbc.reference import MinkReferenceLoop
from homer_wbc.robot_model import load_robot_model

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
REFERENCE_MODEL_XML = REPO_ROOT.parent / "shared" / "models" / "stanford_tidybot" / "tidybot.xml"
GOAL_P50_US = {False: 1000.0, True: 2000.0}  # per full solve, without / with collision avoidance
GOAL_RATIO = 3.0
# "The same solution": joints within 1e-6 rad, or else final pose errors within 1e-6 (m, rad).
# (With collision rows active, 1e-14 round-off differences can flip a nearest-point normal and
# send the two loops down paths 1e-6 apart that end at the same pose error.)
SAME_SOLUTION_TOLERANCE = 1e-6
PROFILE_ROWS = 8


@dataclass(frozen=True)
class WbcBenchConfig:
    """What ``homer bench wbc`` solves, and with which solvers."""

    targets: int = 200
    """number of random reachable targets"""
    seed: int = 0
    """random seed of the start configurations and targets"""
    solver: Literal["daqp", "clarabel", "quadprog", "osqp"] | None = None
    """QP solver to time (default: daqp and clarabel)"""
    model: Literal["project", "reference"] = "project"
    """'project': homer_wbc.robot_model; 'reference': the TidyBot++ MJCF in ../shared/models"""
    profile: bool = False
    """also profile the project's solves (cProfile) and report where the time goes"""


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "wbc",
        help="time the whole-body controller against a plain mink.solve_ik loop (prints JSON)",
        description="Time the whole-body controller's solves against a plain mink.solve_ik loop on the same "
        "random reachable targets, with and without collision avoidance; prints one JSON object.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, WbcBenchConfig)
    parser.set_defaults(func=lambda args: run_bench(config_from_args(WbcBenchConfig, args)))


def _load_model(name: str) -> mujoco.MjModel:
    """The robot model to solve on: the project's or the published reference MJCF."""
    if name == "project":
        return load_robot_model()
    if not REFERENCE_MODEL_XML.is_file():
        raise FileNotFoundError(f"the reference model is not at {REFERENCE_MODEL_XML}")
    return mujoco.MjModel.from_xml_path(str(REFERENCE_MODEL_XML))


Problems = list[tuple[np.ndarray, np.ndarray]]
"""``(q_start (10,), target [x y z qw qx qy qz])`` pairs."""


def make_problems(controller: WholeBodyController, count: int, seed: int) -> Problems:
    """``count`` pairs ``(q_start (10,), target [x y z qw qx qy qz])``, reachable by construction."""
    rng = np.random.default_rng(seed)
    lower, upper = controller.lower + 0.02, controller.upper - 0.02
    problems = []
    for _ in range(count):
        q_start = controller.retract_q + rng.normal(0.0, 0.3, 10)
        q_start[:3] = rng.uniform([-1.0, -1.0, -np.pi], [1.0, 1.0, np.pi])
        q_start = np.clip(q_start, lower, upper)
        q_goal = np.clip(q_start + rng.uniform(-1.0, 1.0, 10) * controller.velocity_limit * controller.dt, lower, upper)
        position, quaternion = controller.ee_pose(q_goal)
        problems.append((q_start, np.concatenate([position, quaternion])))
    return problems


def _percentiles_us(seconds: list[float]) -> tuple[float, float]:
    p50, p95 = np.percentile(np.asarray(seconds) * 1e6, [50, 95])
    return round(float(p50), 1), round(float(p95), 1)


def _profile(controller: WholeBodyController, problems: Problems) -> list[dict[str, object]]:
    profiler = cProfile.Profile()
    profiler.enable()
    for q_start, target in problems:
        controller.solve(q_start, target)
    profiler.disable()
    stats = pstats.Stats(profiler)
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)[:PROFILE_ROWS]
    total = sum(item[1][2] for item in stats.stats.items())
    return [
        {
            "function": f"{pathlib.Path(file).name}:{line}({name})" if file != "~" else name,
            "calls": int(calls),
            "self_us_per_solve": round(own * 1e6 / len(problems), 1),
            "self_share": round(own / total, 3),
        }
        for (file, line, name), (_, calls, own, _, _) in rows
    ]


def bench_entry(
    model: mujoco.MjModel, config: WbcConfig, problems: Problems, progress: tqdm, profile: bool
) -> dict[str, object]:
    """Time the controller and the reference loop on ``problems`` with one config."""
    project, reference = WholeBodyController(model, config), MinkReferenceLoop(model, config)
    for q_start, target in problems[:5]:  # warm up caches and lazy imports
        project.solve(q_start, target)
        reference.solve(q_start, target)
    project_s, reference_s = [], []
    joint_diff = position_diff = orientation_diff = 0.0
    converged = [0, 0]
    iterations = []
    halved = 0  # problems where the controller halved a sub-step to keep the margin (mink's loop does not)
    reference_failures = 0  # problems where mink.solve_ik raised NoSolutionFound (left out of the comparison)
    for q_start, target in problems:
        start = time.perf_counter()
        fast = project.solve(q_start, target)
        project_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        try:
            slow = reference.solve(q_start, target)
        except NoSolutionFound:
            reference_failures += 1
            project_s.pop()
            progress.update(1)
            continue
        reference_s.append(time.perf_counter() - start)
        converged[0] += fast.converged
        converged[1] += slow.converged
        iterations.append(fast.iterations)
        progress.update(1)
        if fast.collision_halvings:
            halved += 1
            continue
        joint_diff = max(joint_diff, float(np.max(np.abs(fast.q_command - slow.q_command))))
        position_diff = max(position_diff, abs(fast.position_error_m - slow.position_error_m))
        orientation_diff = max(orientation_diff, abs(fast.orientation_error_rad - slow.orientation_error_rad))
    project_p50, project_p95 = _percentiles_us(project_s)
    reference_p50, reference_p95 = _percentiles_us(reference_s)
    ratio = reference_p50 / project_p50
    same_solution = (
        joint_diff < SAME_SOLUTION_TOLERANCE or max(position_diff, orientation_diff) < SAME_SOLUTION_TOLERANCE
    )
    entry: dict[str, object] = {
        "solver": config.solver,
        "collision_avoidance": config.collision_avoidance,
        "project_p50_us": project_p50,
        "project_p95_us": project_p95,
        "reference_p50_us": reference_p50,
        "reference_p95_us": reference_p95,
        "ratio_p50": round(ratio, 2),
        "ratio_p95": round(reference_p95 / project_p95, 2),
        "max_joint_diff_rad": joint_diff,
        "max_position_error_diff_m": position_diff,
        "max_orientation_error_diff_rad": orientation_diff,
        "problems_with_collision_halvings": halved,
        "reference_failures": reference_failures,
        "converged_project": converged[0],
        "converged_reference": converged[1],
        "mean_iterations": round(float(np.mean(iterations)), 2),
        "goal_p50_us": GOAL_P50_US[config.collision_avoidance],
        "same_solution": bool(same_solution),
        "goal_met": bool(
            project_p50 <= GOAL_P50_US[config.collision_avoidance] and ratio >= GOAL_RATIO and same_solution
        ),
    }
    if profile:
        entry["profile"] = _profile(project, problems)
    return entry


def run_bench(config: WbcBenchConfig) -> int:
    """Run the bench ``config`` describes and print its JSON result; 2 on a missing model or solver."""
    if config.targets < 1:
        print("homer bench wbc: --targets must be at least 1", file=sys.stderr)
        return 2
    try:
        model = _load_model(config.model)
    except FileNotFoundError as exc:
        print(f"homer bench wbc: {exc}", file=sys.stderr)
        return 2
    solvers = [config.solver] if config.solver else ["daqp", "clarabel"]
    problems = make_problems(WholeBodyController(model), config.targets, config.seed)
    entries = []
    with tqdm(total=len(solvers) * 2 * len(problems), desc="wbc bench", unit="target", file=sys.stderr) as progress:
        for collision in (False, True):
            for solver in solvers:
                try:
                    wbc = WbcConfig(solver=solver, collision_avoidance=collision)
                    entries.append(bench_entry(model, wbc, problems, progress, config.profile))
                except ValueError as exc:  # e.g. an optional solver that is not installed
                    print(f"homer bench wbc: {exc}", file=sys.stderr)
                    return 2
    defaults = WbcConfig()
    print(
        json.dumps(
            {
                "bench": "wbc",
                "model": config.model,
                "targets": len(problems),
                "seed": config.seed,
                "dt_s": defaults.dt,
                "max_iterations": defaults.max_iterations,
                "goal": f"p50 <= {GOAL_P50_US[False]:.0f} us without / {GOAL_P50_US[True]:.0f} us with collision avoidance, "
                f"ratio >= {GOAL_RATIO}, same solution (joints within {SAME_SOLUTION_TOLERANCE} rad or pose errors within "
                f"{SAME_SOLUTION_TOLERANCE} m / rad)",
                "entries": entries,
            },
            indent=2,
        )
    )
    return 0
