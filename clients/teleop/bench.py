"""``homer bench teleop``: the latency of the teleoperation path, with the simulator, on this machine.

A Socket.IO client sends arm-mode messages (a slow circle) at ``rate_hz`` for ``seconds`` to the
real server stepping the real simulator at 10 Hz, and prints one JSON object: the time from a
message's arrival to the step that sends its target (p50/p95, ms; half a control period on
average by construction), the message-to-echo round trip (p50/p95, ms), the control loop's
missed periods, and provenance.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, field

from homer.clients.teleop.config import TaskName

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, finite_number, option, whole_number


@dataclass(frozen=True)
class TeleopBenchConfig:
    """What ``homer bench teleop`` runs."""

    seconds: float = field(default=10.0, metadata=option(parse=finite_number, metavar="S"))
    """how long the client sends"""
    rate_hz: float = field(default=30.0, metadata=option(parse=finite_number, metavar="HZ"))
    """messages per second (a phone sends one per XR frame)"""
    task: TaskName = "cube"
    """which simulated task"""
    image_size: int = field(default=128, metadata=option(parse=whole_number(8), metavar="PX"))
    """square camera image side in pixels (homer teleop's default)"""
    num_points: int = field(default=1024, metadata=option(parse=whole_number(1), metavar="N"))
    """points per fused point cloud (homer teleop's default)"""


def _main(args: argparse.Namespace) -> int:
    config = config_from_args(TeleopBenchConfig, args)
    if not (config.seconds > 0 and config.rate_hz > 0) or math.isinf(config.seconds):
        print("error: --seconds and --rate-hz must be positive")
        return 2
    # The teleop extra (python-socketio, aiohttp) and the simulator load only when the bench runs.
    from homer.clients.teleop.latency import measure_latency

    print(json.dumps(measure_latency(config), indent=2))
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "teleop",
        help="homer teleop's latency: message arrival to the simulator's target, echo round trip (prints JSON)",
        description="Run homer teleop's server with the simulator, send arm-mode messages from a Socket.IO client "
        "and print the latency from a message's arrival to the simulator's next target, the echo round trip, "
        "the control loop's missed periods and provenance.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, TeleopBenchConfig)
    parser.set_defaults(func=_main)
