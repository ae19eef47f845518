"""``homer wbc serve``: the whole-body controller as a gRPC service."""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from dataclasses import dataclass, field
from typing import Literal

import mujoco
from homer.services.server import ServerConfig, configure_logging, serve_until_signalled, start_server
from homer.services.wbc.robot import RobotConfig, tidybot_servicer
from homer.services.wbc.server import (
    DEFAULT_MAX_TARGET_DISTANCE_M,
    SERVICE_NAME,
    WholeBodyControllerServicer,
    add_to_server,
    controller_factory,
)

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_wbc.config import WbcConfig
from homer_wbc.robot_model import ARM_MOUNTS, load_robot_model

DEFAULT_PORT = 50051


@dataclass(frozen=True)
class WbcServeConfig:
    """``homer wbc serve``: the controller's model and settings, and the server's."""

    model: str = field(default="project", metadata=option(metavar="project|MJCF"))
    """'project' or an MJCF file of the same robot"""
    solver: Literal["daqp", "clarabel"] | None = None
    """QP solver (default: the controller's)"""
    collision_avoidance: bool = False
    """keep arm geoms away from the base geoms (slower solves)"""
    max_target_distance_m: float = field(default=DEFAULT_MAX_TARGET_DISTANCE_M, metadata=option(metavar="M"))
    """refuse targets farther than this from the base origin"""
    robot: RobotConfig = field(default_factory=RobotConfig)
    server: ServerConfig = field(default_factory=lambda: ServerConfig(port=DEFAULT_PORT))


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """``homer wbc serve``."""
    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.WholeBodyController over gRPC",
        description="Serve the whole-body controller; prints 'serving ... on HOST:PORT' once healthy.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(serve, WbcServeConfig)
    serve.set_defaults(func=lambda args: run_serve(config_from_args(WbcServeConfig, args)))


def load_model(spec: str, robot: str = "sim") -> mujoco.MjModel:
    """The project model for ``"project"`` (its arm where ``robot`` mounts it), else the MJCF at path ``spec``."""
    if spec == "project":
        return load_robot_model(ARM_MOUNTS[robot])
    path = pathlib.Path(os.path.expandvars(os.path.expanduser(spec)))
    if not path.is_file():
        raise FileNotFoundError(f"--model: no MJCF file at {path} (use 'project' or a path to an .xml)")
    return mujoco.MjModel.from_xml_path(str(path))


def run_serve(config: WbcServeConfig) -> int:
    """Serve until SIGINT/SIGTERM; 2 when the model, the settings or the port are refused."""
    configure_logging(config.server.log_level)
    try:
        model = load_model(config.model, config.robot.robot)
    except (FileNotFoundError, ValueError) as exc:
        print(f"homer wbc serve: {exc}", file=sys.stderr)
        return 2
    overrides: dict[str, object] = {}
    if config.solver is not None:
        overrides["solver"] = config.solver
    if config.collision_avoidance:
        overrides["collision_avoidance"] = True
    on_robot = config.robot.robot == "tidybot"
    if on_robot:
        overrides["dt"] = config.robot.control_period_s  # one solve per Track
    try:
        make_controller = controller_factory(model, WbcConfig(**overrides))
        if on_robot:
            servicer = tidybot_servicer(make_controller, config.robot, config.max_target_distance_m)
        else:
            servicer = WholeBodyControllerServicer(make_controller, config.max_target_distance_m)
    except (ValueError, RuntimeError) as exc:  # RuntimeError: no $HOMER_RPC_AUTHKEY
        print(f"homer wbc serve: {exc}", file=sys.stderr)
        return 2
    try:
        running = start_server([add_to_server(servicer)], [SERVICE_NAME], config.server)
    except (ValueError, OSError) as exc:
        if on_robot:
            servicer.close()
        print(f"homer wbc serve: {exc}", file=sys.stderr)
        return 2
    try:
        return serve_until_signalled(running)
    finally:
        if on_robot:
            servicer.close()  # holds the robot if an episode is running
