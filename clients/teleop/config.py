"""``homer teleop``'s options, one typed frozen dataclass (each field a command-line option)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from homer.clients.sim.tasks import TASK_NAMES

from homer.config_cli import option, whole_number

TaskName = Literal[TASK_NAMES]  # type: ignore[valid-type]
Control = Literal["whole_body", "base_arm"]
CONTROLS: tuple[str, ...] = ("whole_body", "base_arm")
DEFAULT_TLS_DIR = Path.home() / ".cache" / "homer" / "teleop-tls"


@dataclass(frozen=True)
class TeleopRobotConfig:
    """the robot (with --robot tidybot)"""

    wbc: str = field(default="127.0.0.1:50051", metadata=option(metavar="ADDR"))
    """WBC service in robot mode (homer wbc serve --robot tidybot)"""
    token: str | None = field(default=None, metadata=option(metavar="TOKEN"))
    """the WBC service's token (or HOMER_TOKEN)"""
    tls_ca: Path | None = field(default=None, metadata=option(metavar="PEM"))
    """root certificate to verify the WBC service with (turns TLS on)"""
    prompt: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """object prompt recorded with each episode (default: the task's name)"""
    cameras: str = field(default="", metadata=option(metavar="SPECS"))
    """NAME=KIND:ARG,... as homer run --cameras (base1, base2 and wrist)"""
    calibration: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """folder of <camera>_extrinsics.json (homer calibrate)"""
    crop: Literal["homer", "sim"] = field(default="homer", metadata=option(metavar="BOX"))
    """point-cloud crop: homer (the robot's table box) or sim (the stand-in's scenes)"""
    reset_robot: bool = True
    """start each scene with the arm retracted and the gripper open"""
    track_timeout_s: float = field(default=0.5, metadata=option(metavar="S"))
    """deadline of each Track and Measure, s"""


@dataclass(frozen=True)
class TeleopConfig:
    """What ``homer teleop`` serves, simulates and records."""

    task: TaskName
    """which task to teleoperate (the simulated scene; on the robot, the name recorded)"""
    out: Path = field(metadata=option(metavar="DIR"))
    """dataset directory (created, or appended to)"""
    host: str = field(default="127.0.0.1", metadata=option(metavar="ADDR"))
    """address to bind; 0.0.0.0 serves phones on the same network"""
    port: int = field(default=5000, metadata=option(parse=whole_number(0), metavar="PORT"))
    """TCP port of the page and the Socket.IO endpoint (0 picks a free one)"""
    https: bool = False
    """serve HTTPS with a self-signed certificate (Chrome on Android needs a secure context for WebXR)"""
    tls_dir: Path = field(default=DEFAULT_TLS_DIR, metadata=option(metavar="DIR"))
    """where --https keeps its certificate (written once, again when the addresses change)"""
    control: Control = "whole_body"
    """whole_body: arm mode's world pose goes to the WBC, base and arm move together; base_arm: the base
    holds in arm mode (decoupled baselines)"""
    collision_avoidance: bool = True
    """keep the arm off the base in the whole-body controller"""
    seed_start: int = field(default=0, metadata=option(parse=whole_number(0), metavar="SEED"))
    """scene seed of the first scene; reset_env moves to the next"""
    image_size: int = field(default=128, metadata=option(parse=whole_number(8), metavar="PX"))
    """square camera image side in pixels"""
    num_points: int = field(default=1024, metadata=option(parse=whole_number(1), metavar="N"))
    """points per fused point cloud"""
    robot: Literal["sim", "tidybot"] = field(default="sim", metadata=option(metavar="ROBOT"))
    """sim: the simulator; tidybot: TidyBot++ through homer wbc serve --robot tidybot (whole-body control)"""
    tidybot: TeleopRobotConfig = field(default_factory=TeleopRobotConfig)
