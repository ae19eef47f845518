"""The ``homer`` command line; each command lives in the module that owns it, this file only knows where.

A command module exposes ``register(subparsers)`` (a group's modules ``add_subcommands``, a ``homer
bench`` part ``register_bench``), which sets ``func=<callable(args) -> int>``. Every command module
is imported to build the parser, so torch and mujoco are imported only where a command runs.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import NamedTuple

from homer.config_cli import HelpFormatter
from homer.logs import configure_logging

# MuJoCo picks its GL backend at first import; offscreen EGL is the only one on headless hosts.
os.environ.setdefault("MUJOCO_GL", "egl")


class Group(NamedTuple):
    """A command whose subcommands come from ``modules`` (each with ``add_subcommands(subparsers)``)."""

    help: str
    modules: tuple[str, ...]


# command -> module with register(subparsers), or a Group
COMMANDS: dict[str, str | Group] = {
    "wbc": Group("the whole-body controller service", ("homer.services.wbc.cli",)),
    "keypoints": Group(
        "the keypoint service (prompted pixel -> 3D point) and its clients",
        ("homer.services.keypoints.cli", "homer.clients.keypoints.cli"),
    ),
    "policy": Group("the policy service (keypose + dense sub-policies)", ("homer.services.policy.cli",)),
    "robot": Group(
        "the robot: stand-in servers, replay", ("homer.clients.robot.standin", "homer.clients.robot.replay")
    ),
    "collect": "homer.clients.sim.collect",
    "replay": "homer.clients.sim.replay",
    "info": "homer.clients.sim.info",
    "train": "homer_policy.train.cli",
    "eval": "homer.clients.evaluate",
    "fit": "homer_policy.keypose.fit",
    "breakdown": "homer.clients.breakdown",
    "up": "homer.services.launcher",
    "demo": "homer.clients.demo",
    "benchmark": "homer.clients.benchmark",
    "calibrate": "homer.clients.robot.calibrate",
    "run": "homer.clients.robot.run",
    "annotate": "homer.clients.annotate.cli",
    "teleop": "homer.clients.teleop.cli",
}

# homer bench <part> -> module with register_bench(parser)
BENCHES: dict[str, str] = {
    "wbc": "homer_wbc.bench",
    "sim": "homer.clients.sim.bench",
    "policy": "homer_policy.bench",
    "serve": "homer.clients.bench.serve",
    "evaluation": "homer.clients.bench.evaluation",
    "keypoints": "homer.clients.keypoints.bench",
    "standin": "homer.clients.robot.bench_standin",
    "teleop": "homer.clients.teleop.bench",
}


def _add_group(sub: argparse._SubParsersAction, name: str, group: Group) -> None:
    """``homer <name> SUBCOMMAND``, its subcommands added by each module of ``group``."""
    parser = sub.add_parser(name, help=group.help, description=group.help, formatter_class=HelpFormatter)
    group_sub = parser.add_subparsers(dest=f"{name}_command", metavar="SUBCOMMAND")
    group_sub.required = True
    for module_name in group.modules:  # a missing module is a packaging bug, so it raises
        importlib.import_module(module_name).add_subcommands(group_sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="homer",
        description="HoMeR: hybrid whole-body policies for mobile robots.",
        formatter_class=HelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, entry in COMMANDS.items():
        if isinstance(entry, Group):
            _add_group(sub, name, entry)
        else:
            importlib.import_module(entry).register(sub)

    bench = sub.add_parser(
        "bench", help="performance benchmarks; each prints one JSON object", formatter_class=HelpFormatter
    )
    bench_sub = bench.add_subparsers(dest="part", metavar="PART")
    bench_sub.required = True
    for module_name in BENCHES.values():
        importlib.import_module(module_name).register_bench(bench_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging()
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
