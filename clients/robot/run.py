"""``homer run --robot tidybot``: one episode of the hybrid agent on the robot, through the three services.

The policy server's ``GetInfo`` says what the laptop needs (cameras, image size, points, chunk
length, HoMeR-Cond or not); the WBC server (``homer wbc serve --robot tidybot``) drives the robot;
the keypoint server gives HoMeR-Cond its salient point from ``--prompt``. The loop:
``homer.clients.robot.loop``; the observation: ``homer.clients.robot.observe``; cameras:
``homer.clients.robot.camera_specs``. Ctrl-C or SIGTERM stops the robot (it holds) and ends the episode.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from homer.clients.remote import RemoteConfig, RemoteStack, ServiceAddresses
from homer.clients.robot.camera_specs import open_cameras, parse_camera_specs
from homer.clients.robot.loop import LateChunkTrimmer, RobotLoop, RunReport
from homer.clients.robot.observe import CROP_BOXES, POINT_CLOUD_CAMERAS, ObserveConfig, RobotObserver
from homer_client.channel import ServiceError
from homer_client.vocabulary import ControlForm
from homer_client.wbc import WbcClient

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option, whole_number
from homer_policy.agent import AgentConfig, HybridAgent
from homer_policy.data.store import DatasetWriter
from homer_robot.cameras.base import Camera


@dataclass(frozen=True)
class RobotServices(ServiceAddresses):
    """services"""

    track_timeout_s: float = field(default=0.5, metadata=option(metavar="S"))
    """deadline of each Track (one attempt), s"""

    def remote_config(self) -> RemoteConfig:
        """The same services as ``homer eval --remote`` names them."""
        shared = {f.name: getattr(self, f.name) for f in dataclasses.fields(ServiceAddresses)}
        return RemoteConfig(remote=True, **shared)


@dataclass(frozen=True)
class RunConfig:
    """What ``homer run`` runs: the robot, the task, the cameras, the loop, the agent, the services."""

    robot: Literal["tidybot"] = field(metadata=option(metavar="ROBOT"))
    """the robot: tidybot (TidyBot++ through the WBC server)"""
    task: str = field(metadata=option(metavar="NAME"))
    """the task's name, recorded with the episode (e.g. cube)"""
    prompt: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """object prompt for the keypoint server (HoMeR-Cond)"""
    cameras: str = field(default="", metadata=option(metavar="SPEC"))
    """NAME=KIND:ARG,...: realsense:SERIAL, rtsp:URL, recorded:PATH, standin:PORT"""
    calibration: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """folder of NAME_extrinsics.json camera extrinsics (homer calibrate)"""
    out: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """record the episode into this dataset folder"""
    max_steps: int = field(default=600, metadata=option(parse=whole_number(1), metavar="N"))
    """end the episode after N control periods"""
    control_hz: float = field(default=10.0, metadata=option(metavar="HZ"))
    """control rate"""
    max_frame_age_s: float = field(default=0.25, metadata=option(metavar="S"))
    """an older camera frame holds the robot, ends the episode"""
    crop: Literal["homer", "sim"] = field(default="homer", metadata=option(metavar="BOX"))
    """point-cloud crop: homer (the robot's table box) or sim (the simulator's, stand-in)"""
    reset: bool = True
    """reset the robot first (arm retract, gripper open)"""
    seed: int = field(default=0, metadata=option(metavar="SEED"))
    """the dense policy's noise seed"""
    salient_point: Literal["auto", "none", "keypoints"] = field(default="auto", metadata=option(metavar="SOURCE"))
    """keypoints or none; auto: keypoints for HoMeR-Cond"""
    json: bool = False
    """print the report as JSON"""
    agent: AgentConfig = field(default_factory=AgentConfig)
    services: RobotServices = field(default_factory=RobotServices)


def parse_config(argv: list[str]) -> RunConfig:
    """The config ``homer run <argv>`` runs (bad flags exit as the command does)."""
    parser = argparse.ArgumentParser(prog="homer run")
    add_config_arguments(parser, RunConfig)
    return config_from_args(RunConfig, parser.parse_args(list(argv)))


@contextlib.contextmanager
def stop_on_signals(loop: RobotLoop) -> Iterator[None]:
    """SIGINT and SIGTERM ask ``loop`` to stop (in the main thread; elsewhere nothing is installed)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    names = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}
    previous = {
        sig: signal.signal(sig, lambda s, _f: loop.request_stop(f"operator stop ({names[s]})")) for sig in names
    }
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run(config: RunConfig, cameras: Mapping[str, Camera] | None = None) -> RunReport:
    """One episode as ``config`` says (``cameras``: already open ones instead of ``config.cameras``)."""
    owned: dict[str, Camera] = {}
    if cameras is None:
        cameras = owned = open_cameras(parse_camera_specs(config.cameras), config.calibration)
    services = config.services
    try:
        stack = RemoteStack.connect(services.remote_config(), keypoints=config.salient_point != "none")
        try:
            return _run_with(config, stack, cameras)
        finally:
            stack.close()
    finally:
        for camera in owned.values():
            camera.close()


def _run_with(config: RunConfig, stack: RemoteStack, cameras: Mapping[str, Camera]) -> RunReport:
    services = config.services
    info = stack.policy.info()
    if info.control is not ControlForm.WHOLE_BODY:
        raise ValueError(
            f"the policy server serves {info.control} (B+A) policies; homer run drives whole-body ones "
            "(base + arm policies run in simulation: homer eval --remote)"
        )
    source = config.salient_point
    if source == "auto":
        source = "keypoints" if info.conditioned else "none"
    salient_fn = None
    if source == "keypoints":
        if not config.prompt:
            raise ValueError("--prompt: HoMeR-Cond asks the keypoint server for the prompt's object; give one")
        salient_fn = lambda obs: stack.locate(config.prompt, obs)  # noqa: E731
    image_hw = tuple(info.image_hw) if all(info.image_hw) else (128, 128)
    observer = RobotObserver(
        cameras,
        ObserveConfig(
            image_hw=image_hw,
            num_points=info.num_points or 1024,
            max_frame_age_s=config.max_frame_age_s,
            crop_box_arm_mount=CROP_BOXES[config.crop],
            cameras=tuple(dict.fromkeys([*stack.cameras, *POINT_CLOUD_CAMERAS])),  # the keypoint server's too
        ),
    )
    period_s = 1.0 / config.control_hz
    trimmer = LateChunkTrimmer(stack.dense, period_s, stack.execute_steps) if stack.dense is not None else None
    agent_config = dataclasses.replace(config.agent, cameras=tuple(stack.cameras), execute_steps=stack.execute_steps)
    agent = HybridAgent(stack.keypose, trimmer, agent_config, salient_point_fn=salient_fn)
    stack.reset(config.prompt or config.task, config.seed)
    writer = None
    if config.out is not None:
        writer = DatasetWriter(
            config.out,
            cameras=observer.config.cameras,
            image_size=image_hw,
            control_hz=config.control_hz,
            num_points=observer.config.num_points,
            metadata={"robot": config.robot, "policy": info.keypose_checkpoint or info.dense_checkpoint},
        )
    track_client = WbcClient(services.wbc, timeout_s=services.track_timeout_s, **services.channel_options())
    try:
        loop = RobotLoop(track_client, observer, agent, config.control_hz, trimmer)
        episode_id = f"{config.task}-{time.strftime('%Y%m%dT%H%M%S', time.gmtime())}"
        with stop_on_signals(loop):
            return loop.run(episode_id, config.max_steps, config.reset, writer, config.task)
    finally:
        track_client.close()


def _main(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(RunConfig, args)
        report = run(config)
    except ValueError as exc:
        print(f"homer run: {exc}", file=sys.stderr)
        return 2
    except (ServiceError, OSError, RuntimeError) as exc:  # a service down, a camera that would not open
        print(f"homer run: {exc}", file=sys.stderr)
        return 1
    if config.json:
        print(json.dumps(dataclasses.asdict(report), indent=2))
    else:
        print(
            f"episode {report.episode_id}: {report.ended} after {report.steps} steps, "
            f"{report.missed_periods} missed periods, {report.trimmed_actions} late actions dropped, "
            f"robot {'held' if report.held else 'NOT confirmed held'}"
            + (f", recorded in {report.recorded}" if report.recorded else "")
        )
    if report.error:
        print(f"homer run: {report.error}", file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "run",
        help="run the hybrid agent on the robot (TidyBot++ through the services)",
        description="One episode on the robot: observe, act, Track at the control rate; Ctrl-C holds it.",
        usage="homer run --robot tidybot --task NAME --cameras SPEC [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, RunConfig)
    parser.set_defaults(func=_main)
