"""The stand-in robot's stack for tests: ``homer robot standin`` (base, arm and camera servers) in a
subprocess, the arguments that point ``homer wbc serve --robot tidybot`` and ``homer run`` at it,
and the checks that the robot holds (its arm joints and base stop changing)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from homer_robot import tidybot

CAMERAS = ("base1", "base2", "wrist")
SHIPPED_POLICY = Path(__file__).parents[1] / "homer_policy" / "pretrained" / "cube_cond_cpu"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Standin:
    """A running ``homer robot standin`` and its ports."""

    process: subprocess.Popen
    base_port: int
    arm_port: int
    camera_port: int

    def wbc_arguments(self) -> list[str]:
        """``homer wbc serve`` flags that drive this stand-in."""
        return (
            ["--robot", "tidybot"]
            + ["--base-server", f"127.0.0.1:{self.base_port}"]
            + [
                "--arm-server",
                f"127.0.0.1:{self.arm_port}",
            ]
        )

    def cameras(self) -> str:
        """``homer run --cameras`` for the stand-in's rendered cameras."""
        return ",".join(f"{cam}=standin:{self.camera_port}" for cam in CAMERAS)

    def arm(self) -> tidybot.ArmProxy:
        return tidybot.connect_arm(("127.0.0.1", self.arm_port))

    def base(self) -> tidybot.BaseProxy:
        return tidybot.connect_base(("127.0.0.1", self.base_port))


@contextlib.contextmanager
def standin_robot(task: str = "cube", seed: int = 0) -> Iterator[Standin]:
    """``homer robot standin`` on free ports (the caller sets ``HOMER_RPC_AUTHKEY``); stopped after."""
    standin = Standin(None, free_port(), free_port(), free_port())  # type: ignore[arg-type]
    command = [sys.executable, "-m", "homer.cli", "robot", "standin", "--task", task, "--seed", str(seed)]
    command += ["--base-port", str(standin.base_port), "--arm-port", str(standin.arm_port)]
    command += ["--camera-port", str(standin.camera_port)]
    standin.process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        line = standin.process.stdout.readline()
        assert "stand-in robot" in line and f"cameras 127.0.0.1:{standin.camera_port}" in line, line
        yield standin
    finally:
        standin.process.terminate()
        standin.process.wait(timeout=10)


def run_arguments(standin: Standin, wbc: str, policy: str, keypoints: str, max_steps: int = 40) -> list[str]:
    """``homer run`` flags for the cube task on ``standin`` through the three services."""
    return ["--robot", "tidybot", "--task", "cube", "--prompt", "green cube", "--cameras", standin.cameras()] + [
        "--crop",
        "sim",
        "--wbc",
        wbc,
        "--policy-server",
        policy,
        "--keypoints",
        keypoints,
        "--max-steps",
        str(max_steps),
        # Generous for a loaded 2-core test machine, where rendering, two policies and physics share
        # the cores: the defaults (0.25 s, 0.5 s) are for a real robot's laptop.
        "--max-frame-age-s",
        "1.0",
        "--track-timeout-s",
        "2.0",
    ]


def wait_for(predicate: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.02) -> float:
    """Seconds until ``predicate()`` held; fails the test after ``timeout_s``."""
    start = time.monotonic()
    while not predicate():
        if time.monotonic() - start > timeout_s:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(poll_s)
    return time.monotonic() - start


def robot_state(standin: Standin) -> np.ndarray:
    """The arm's 7 joints (rad) and the base pose in the odometry frame (x m, y m, theta rad)."""
    arm, base = standin.arm(), standin.base()
    return np.concatenate([np.asarray(arm.get_qpos()), np.asarray(base.get_state()[tidybot.BASE_POSE])])


def assert_held(standin: Standin, duration_s: float = 0.4, atol: float = 2e-3) -> None:
    """The arm joints and the base stay where they are for ``duration_s``."""
    before = robot_state(standin)
    time.sleep(duration_s)
    np.testing.assert_allclose(robot_state(standin), before, atol=atol)
