"""The ``homer`` command line.

Each top-level command lives in the module that owns it; this file only knows where. A
command module exposes ``register(subparsers)``, which adds its parser and sets
``func=<callable(args) -> int>`` as the parser default. Command modules keep heavy imports
(torch, mujoco rendering) inside their functions so that ``homer --help`` and the robot-side
commands stay light.

``homer bench <part>`` is shared: each part names a module exposing ``register_bench(parser)``
with the same contract.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# MuJoCo picks its GL backend at first import; offscreen EGL is the only one on headless hosts.
os.environ.setdefault("MUJOCO_GL", "egl")

# command -> module with register(subparsers)
COMMANDS: dict[str, str] = {
    "wbc": "homer.services.wbc.cli",
    "keypoints": "homer.services.keypoints.cli",
    "policy": "homer.services.policy.cli",
    "collect": "homer.clients.sim.collect",
    "replay": "homer.clients.sim.replay",
    "info": "homer.clients.sim.info",
    "train": "homer_policy.train.cli",
    "eval": "homer.clients.evaluate",
    "breakdown": "homer.clients.breakdown",
    "up": "homer.services.launcher",
    "demo": "homer.clients.demo",
    "benchmark": "homer.clients.benchmark",
}

# homer bench <part> -> module with register_bench(parser)
BENCHES: dict[str, str] = {
    "wbc": "homer_wbc.bench",
    "sim": "homer.clients.sim.bench",
    "policy": "homer_policy.bench",
    "serve": "homer.clients.bench.serve",
    "keypoints": "homer.clients.keypoints.bench",
}


def _modules(table: dict[str, str]) -> dict[str, object]:
    """Import every module of ``table`` (a missing one is a packaging bug, so it raises)."""
    return {name: importlib.import_module(module_name) for name, module_name in table.items()}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="homer",
        description="HoMeR: hybrid whole-body policies for mobile robots.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in _modules(COMMANDS).values():
        module.register(sub)  # type: ignore[attr-defined]

    bench = sub.add_parser("bench", help="performance benchmarks; each prints one JSON object")
    bench_sub = bench.add_subparsers(dest="part", metavar="PART")
    bench_sub.required = True
    for module in _modules(BENCHES).values():
        module.register_bench(bench_sub)  # type: ignore[attr-defined]
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
