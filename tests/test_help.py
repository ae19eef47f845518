"""``--help`` of every ``homer`` command and subcommand fits on one screen (52 lines at 100 columns)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Iterator

import pytest

from homer.cli import build_parser

MAX_LINES = 52


def commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[tuple[str, ...]]:
    """The path of every parser below ``parser`` (and its own), depth first."""
    yield path
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                yield from commands(child, (*path, name))


def parser_at(root: argparse.ArgumentParser, path: tuple[str, ...]) -> argparse.ArgumentParser:
    parser = root
    for name in path:
        (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        parser = action.choices[name]
    return parser


def test_every_help_fits_on_one_screen(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")  # read by argparse's default formatter
    root = build_parser()
    paths = list(commands(root))
    # the walk reaches groups gathered from several modules, and the bench parts
    assert {("keypoints", "serve"), ("keypoints", "locate"), ("keypoints", "annotate"), ("up",)} <= set(paths)
    assert ("bench", "serve") in paths and len(paths) > 20
    too_long = {}
    for path in paths:
        lines = parser_at(root, path).format_help().splitlines()
        if len(lines) > MAX_LINES:
            too_long[" ".join(("homer", *path))] = len(lines)
    assert not too_long, f"--help longer than {MAX_LINES} lines: {too_long}"


def test_homer_help_runs_without_the_optional_extras() -> None:
    """Every command module is imported to build the parser: none may need an extra at import time
    (OpenCV, RealSense, viser, python-socketio, aiohttp, MolMo's transformers, torch, Ray)."""
    blocked = ["cv2", "pyrealsense2", "viser", "socketio", "engineio", "aiohttp", "transformers", "torch", "ray"]
    code = (
        "import sys\n"
        f"for name in {blocked!r}: sys.modules[name] = None  # importing it raises ImportError\n"
        "from homer.cli import main\n"
        "sys.exit(main(['--help']))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "teleop" in result.stdout and "annotate" in result.stdout and "calibrate" in result.stdout
