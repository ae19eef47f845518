"""``homer bench standin``: the shipped HoMeR-Cond policy on the stand-in robot through the real path, and in ``homer eval``.

Each episode gets a stand-in (base, arm and camera servers, in this process) built from its seed,
its own ``homer wbc serve --robot tidybot`` (a fresh link to the new servers); the policy and
keypoint servers run once for all; ``homer run``'s loop (in this process) drives it for the task's
step cap. Success on the stand-in: the simulator's success test on the stand-in's MuJoCo state
(``SimRobot.task_success``), polled while the episode runs. Then ``homer eval`` (in-process) on the
same seeds. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import socket
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig
from homer.clients.robot.run import RobotServices, RunConfig, run
from homer.clients.robot.standin import StandinConfig, StandinServers
from homer.clients.robot.standin_cameras import StandinCameraServer
from homer.clients.sim.tasks import make_task
from homer.clients.software import cpu_cores, cpu_model, software_versions
from homer.services.launcher import service_process

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option, whole_number
from homer_robot import tidybot

SHIPPED_POLICY = Path(__file__).resolve().parents[2] / "homer_policy" / "pretrained" / "cube_cond_cpu"
CAMERAS = ("base1", "base2", "wrist")
SUCCESS_POLL_S = 0.05


@dataclass(frozen=True)
class StandinBenchConfig:
    """What ``homer bench standin`` runs: episodes of the cube task on the stand-in and in ``homer eval``."""

    episodes: int = field(default=10, metadata=option(parse=whole_number(1), metavar="N"))
    """episodes (seeds SEED .. SEED+N-1) on each path"""
    seed_start: int = field(default=100000, metadata=option(metavar="SEED"))
    """first seed (default: the held-out range)"""
    policy: Path = field(default=SHIPPED_POLICY, metadata=option(metavar="DIR"))
    """run folder with keypose/ and dense/ (default: the shipped cube_cond_cpu)"""
    max_steps: int | None = field(default=None, metadata=option(parse=whole_number(1), metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    prompt: str = field(default="green cube", metadata=option(metavar="TEXT"))
    """object prompt for the keypoint server"""
    skip_eval: bool = False
    """only the stand-in episodes"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _SuccessWatch:
    """Polls ``robot.task_success()`` in a thread; ``succeeded`` once it held at any poll."""

    def __init__(self, robot: Any) -> None:
        self.robot, self.succeeded = robot, False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="standin-bench-success", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while not self._stop.wait(SUCCESS_POLL_S):
            self.succeeded = self.succeeded or self.robot.task_success()

    def close(self) -> bool:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.succeeded = self.succeeded or self.robot.task_success()
        return self.succeeded


def standin_episode(
    seed: int, max_steps: int, config: StandinBenchConfig, policy: str, keypoints: str, authkey: bytes
) -> dict[str, Any]:
    """One episode on a fresh stand-in built from ``seed`` with its own WBC server."""
    base_port, arm_port, camera_port = _free_port(), _free_port(), _free_port()
    standin = StandinConfig(base_port=base_port, arm_port=arm_port, task="cube", seed=seed, camera_port=camera_port)
    servers = StandinServers(standin, authkey)
    cameras = StandinCameraServer(servers.robot, camera_port, authkey)
    watch = _SuccessWatch(servers.robot)
    robot = ["--robot", "tidybot", "--base-server", f"127.0.0.1:{base_port}", "--arm-server", f"127.0.0.1:{arm_port}"]
    try:
        with service_process("wbc", robot) as wbc:
            run_config = RunConfig(
                robot="tidybot",
                task="cube",
                prompt=config.prompt,
                cameras=",".join(f"{name}=standin:{camera_port}" for name in CAMERAS),
                crop="sim",
                max_steps=max_steps,
                seed=seed,
                services=RobotServices(wbc=wbc.address, policy_server=policy, keypoints=keypoints),
            )
            report = run(run_config)
    finally:
        success = watch.close()
        cameras.close()
        servers.close()
    return {
        "seed": seed,
        "success": success,
        "ended": report.ended,
        "error": report.error,
        "steps": report.steps,
        "missed_periods": report.missed_periods,
        "late_chunks": report.late_chunks,
        "held": report.held,
        "wall_s": round(report.wall_s, 2),
    }


def run_bench(config: StandinBenchConfig) -> dict[str, Any]:
    """Both paths on the same seeds; the JSON-ready result."""
    os.environ.setdefault(tidybot.AUTHKEY_ENV, secrets.token_hex(16))  # the stand-in's, this process's children
    authkey = tidybot.authkey_from_env()
    seeds = list(range(config.seed_start, config.seed_start + config.episodes))
    task_cap = make_task("cube").max_steps
    max_steps = task_cap if config.max_steps is None else min(config.max_steps, task_cap)
    started = time.time()
    episodes = []
    with contextlib.ExitStack() as stack:
        policy = stack.enter_context(service_process("policy", ["--policy", str(config.policy), "--threads", "1"]))
        keypoints = stack.enter_context(service_process("keypoints", ["--backend", "color"]))
        for seed in seeds:
            episodes.append(standin_episode(seed, max_steps, config, policy.address, keypoints.address, authkey))
    standin_wall_s = time.time() - started
    result: dict[str, Any] = {
        "task": "cube",
        "policy": str(config.policy),
        "seeds": [seeds[0], seeds[-1]],
        "max_steps": max_steps,
        "standin": {
            "successes": sum(e["success"] for e in episodes),
            "episodes": len(episodes),
            "mean_steps": sum(e["steps"] for e in episodes) / len(episodes),
            "missed_periods": sum(e["missed_periods"] for e in episodes),
            "wall_s": round(standin_wall_s, 1),
            "per_episode": episodes,
        },
    }
    if not config.skip_eval:
        started = time.time()
        eval_config = EvalConfig(
            task="cube",
            episodes=config.episodes,
            seed_start=config.seed_start,
            max_steps=max_steps,
            policy=config.policy,
        )
        (summary,) = evaluate(eval_config)
        result["eval"] = {
            "successes": summary.successes,
            "episodes": summary.episodes,
            "mean_steps": summary.mean_steps,
            "wall_s": round(time.time() - started, 1),
            "per_episode": [
                {"seed": r.seed, "success": r.success, "steps": r.steps, "error": r.error} for r in summary.results
            ],
        }
    result["provenance"] = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_model": cpu_model(),
        "cpu_cores": cpu_cores(),
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        "config": {k: str(v) for k, v in asdict(config).items()},
        **software_versions(),
    }
    return result


def _main(args: argparse.Namespace) -> int:
    print(json.dumps(run_bench(config_from_args(StandinBenchConfig, args)), indent=2))
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "standin",
        help="HoMeR-Cond on the stand-in robot (the real path) vs homer eval on the same seeds (prints JSON)",
        description="Run the shipped HoMeR-Cond policy on the stand-in robot through the real path (stand-in "
        "servers, homer wbc serve --robot tidybot, policy and keypoint servers, homer run's loop) and in "
        "homer eval on the same cube seeds; prints success counts, per-episode outcomes and provenance.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, StandinBenchConfig)
    parser.set_defaults(func=_main)
