"""``homer robot replay``: play a recorded episode's commands back through the WBC service, for offline checks.

The episode is one ``homer run`` recorded (``homer_policy.data.store``): each step's commanded
end-effector target (world = the base at ``StartEpisode``) and gripper, its policy mode and its
observation time. Replay sends ``StartEpisode``, then each target by ``Track`` at the recorded times
(or ``--speed`` times faster), then ``Stop``, so the robot holds. Each measured state is set against
the one recorded: ``Track`` ``k`` solves from the state measured just before it, as ``homer run``
measured the state observation ``k`` was made from.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from homer.clients.robot.loop import RobotWbc
from homer.clients.robot.observe import RobotKinematics
from homer.clients.robot.run import stop_on_signals
from homer_client.channel import ServiceError, token_or_env
from homer_client.vocabulary import ObsKey, PolicyMode
from homer_client.wbc import RobotState, WbcClient

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.store import DatasetError, Episode, open_dataset
from homer_robot import frames
from homer_wbc.robot_model import RETRACT_Q


@dataclass(frozen=True)
class ReplayConfig:
    """What ``homer robot replay`` plays back, and where to."""

    dataset: Path = field(metadata=option(positional=True, metavar="DATASET"))
    """dataset folder homer run --out recorded"""
    episode: str = field(default="-1", metadata=option(metavar="INDEX|NAME"))
    """the episode: its position (-1: the last) or its name"""
    wbc: str = field(default="127.0.0.1:50051", metadata=option(metavar="ADDR"))
    """WBC server (homer wbc serve --robot tidybot)"""
    token: str | None = field(default=None, metadata=option(metavar="TOKEN"))
    """shared-secret token for the WBC server (or HOMER_TOKEN)"""
    track_timeout_s: float = field(default=0.5, metadata=option(metavar="S"))
    """deadline of each Track (one attempt), s"""
    speed: float = field(default=1.0, metadata=option(metavar="X"))
    """play X times the recorded rate"""
    reset: bool = True
    """reset the robot first (arm retract, gripper open), as homer run does"""
    json_lines: bool = False
    """print each step (sent, commanded, measured) as a JSON line before the summary"""


@dataclass
class ReplayReport:
    """How a replay went; ``max_position_error_m``: recorded vs now-measured end effector, over the steps."""

    dataset: str
    episode: str
    episode_id: str
    recorded_steps: int
    sent: int = 0  # Tracks answered
    ended: str = ""  # done, stopped, error
    error: str = ""
    max_position_error_m: float = 0.0
    final_position_error_m: float = 0.0  # measured at Stop vs the last target
    held: bool = False  # Stop answered: the robot holds
    wall_s: float = 0.0


def recorded_commands(episode: Episode) -> dict[str, np.ndarray]:
    """The episode's commands: targets (T, 7), grippers (T,), policy-mode labels (T,), times (T,) s from
    the first, and the recorded end-effector positions (T, 3), world."""
    steps = episode.num_steps
    times_s = np.asarray(episode.attrs.get("observed_at_s") or [], np.float64)
    if len(times_s) != steps:  # not recorded by homer run: the dataset's control rate
        times_s = np.arange(steps, dtype=np.float64) / float(episode.meta.control_hz)
    return {
        "targets": np.asarray(episode["action/ee_target_world"][:], np.float64),
        "grippers": np.asarray(episode["action/gripper"][:], np.float64),
        "modes": np.asarray(episode["action/mode"][:]),
        "times_s": times_s - times_s[0] if steps else times_s,
        "ee_positions_world": np.asarray(episode[ObsKey.EE_POSE_WORLD][:], np.float64)[:, :3],
    }


class Replayer:
    """Sends one recorded episode through ``wbc``; ``request_stop`` (the signal handlers) ends it early."""

    def __init__(self, wbc: RobotWbc, out: TextIO | None = None) -> None:
        self.wbc, self.out = wbc, out
        self.kinematics = RobotKinematics()
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self.world_from_odom = np.eye(4)
        self._model_arm_q = RETRACT_Q[3:].copy()  # the model's unwrapped joints, followed step to step

    def request_stop(self, reason: str = "operator stop") -> None:
        """Ask the replay to stop before the next Track (the signal handlers call this)."""
        self.stop_reason = self.stop_reason or reason
        self.stop_requested.set()

    def ee_position_world(self, measured: RobotState) -> np.ndarray:
        """(3,) the pinch point of ``measured``, in the episode's world (forward kinematics as homer run)."""
        base_pose_world = frames.base_pose_world_from_odom(measured.base_pose_odom, self.world_from_odom)
        self._model_arm_q = frames.arm_q_to_model(measured.arm_q, self._model_arm_q)
        self.kinematics.update(np.concatenate([base_pose_world, self._model_arm_q]))
        return self.kinematics.ee_pose_world()[:3]

    def play(self, commands: dict[str, np.ndarray], report: ReplayReport, speed: float, reset: bool) -> None:
        """StartEpisode, a Track per recorded step at its time, Stop (always); fills ``report``."""
        targets, recorded_ee = commands["targets"], commands["ee_positions_world"]
        errors: list[float] = []
        start_s = time.monotonic()
        try:
            measured = self.wbc.start_episode(report.episode_id, reset=reset)
            self.world_from_odom = frames.world_from_odom_at_episode_start(measured.base_pose_odom)
            self._model_arm_q = RETRACT_Q[3:].copy()
            errors.append(float(np.linalg.norm(self.ee_position_world(measured) - recorded_ee[0])))
            t0 = time.monotonic()
            report.ended = "done"
            for k, target in enumerate(targets):
                if self.stop_requested.wait(max(0.0, t0 + commands["times_s"][k] / speed - time.monotonic())):
                    report.ended = "stopped"
                    break
                gripper = float(commands["grippers"][k])
                result = self.wbc.track(report.episode_id, target[:3], target[3:], gripper)
                report.sent += 1
                ee = self.ee_position_world(result.measured)  # measured just before command k, as observation k was
                error = float(np.linalg.norm(ee - recorded_ee[k]))
                errors.append(error)
                if self.out is not None:
                    step = {
                        "step": k,
                        "t_s": time.monotonic() - t0,
                        "mode": PolicyMode.from_label(commands["modes"][k]),
                    }
                    step["sent"] = {"position": target[:3], "quaternion": target[3:], "gripper": gripper}
                    step["command"] = {"base_pose_odom": result.base_pose_odom_command, "arm_q": result.arm_q_command}
                    step["measured"] = {**dataclasses.asdict(result.measured), "ee_position_world": ee}
                    step["position_error_m"] = error  # vs the recorded observation this step was decided from
                    print(json.dumps(_jsonable(step)), file=self.out, flush=True)
        except (ServiceError, RuntimeError, OSError) as exc:
            report.ended, report.error = "error", f"{type(exc).__name__}: {exc}"
        finally:
            self._hold(report, targets)
        report.max_position_error_m = max(errors, default=0.0)
        report.wall_s = time.monotonic() - start_s

    def _hold(self, report: ReplayReport, targets: np.ndarray) -> None:
        try:
            held = self.wbc.stop(reason=f"homer robot replay: {self.stop_reason or report.ended or 'interrupted'}")
        except Exception as exc:  # the WBC's watchdog holds the robot without Tracks anyway
            report.error = report.error or f"Stop failed: {type(exc).__name__}: {exc}"
            return
        report.held = True
        if report.sent:
            report.final_position_error_m = float(
                np.linalg.norm(self.ee_position_world(held) - targets[report.sent - 1, :3])
            )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, PolicyMode):
        return value.value
    if isinstance(value, (np.ndarray, np.generic, float)):
        return np.round(np.asarray(value, np.float64), 6).tolist()
    return value


def replay(config: ReplayConfig, wbc: RobotWbc | None = None, out: TextIO | None = None) -> ReplayReport:
    """Replay ``config``'s episode through ``wbc`` (default: a client of ``config.wbc``); steps to ``out``."""
    if config.speed <= 0:
        raise ValueError(f"--speed must be positive, got {config.speed:g}")
    dataset = open_dataset(config.dataset)
    index: int | str = int(config.episode) if config.episode.lstrip("-").isdigit() else config.episode
    episode = dataset.episode(index)
    if episode.num_steps == 0:
        raise DatasetError(f"episode {episode.name} of {config.dataset} has no steps")
    commands = recorded_commands(episode)
    recorded_id = str(episode.attrs.get("episode_id") or episode.name)
    report = ReplayReport(str(config.dataset), episode.name, f"replay-{recorded_id}", episode.num_steps)
    client = None
    if wbc is None:
        wbc = client = WbcClient(config.wbc, token=token_or_env(config.token), timeout_s=config.track_timeout_s)
    try:
        replayer = Replayer(wbc, out)
        with stop_on_signals(replayer):
            replayer.play(commands, report, config.speed, config.reset)
    finally:
        if client is not None:
            client.close()
    return report


def _main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(ReplayConfig, args)
        report = replay(config, out=sys.stdout if config.json_lines else None)
    except (ValueError, KeyError, IndexError, FileNotFoundError) as exc:  # bad flags, no such dataset/episode
        print(f"homer robot replay: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(_jsonable(dataclasses.asdict(report))))
    if report.error:
        print(f"homer robot replay: {report.error}", file=sys.stderr)
        return 1
    return 0


def add_subcommands(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="play a recorded episode's targets back through the WBC server (offline checks)",
        description="StartEpisode, one Track per recorded step at the recorded times, then Stop; prints a "
        "summary JSON (max recorded vs measured end-effector error) and, with --json-lines, each step.",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, ReplayConfig)
    parser.set_defaults(func=_main)
