"""``homer robot standin`` starts the camera server beside the base and arm servers; ``--camera-port 0`` leaves it out."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import subprocess
import sys

from homer.clients.robot.standin_cameras import StandinCamera

from homer_robot import tidybot
from tests.robot_stack import free_port, standin_robot


def test_homer_robot_standin_serves_its_rendered_cameras_in_the_same_process(monkeypatch) -> None:
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, "standin-cameras-cli")
    with standin_robot() as standin:
        frame = StandinCamera(str(standin.camera_port), "base1").read(timeout_s=10.0)
        assert frame.rgb.shape == (128, 128, 3) and frame.depth_m is not None


def test_homer_robot_standin_with_camera_port_0_serves_no_cameras(monkeypatch) -> None:
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, "standin-cameras-cli")
    command = [sys.executable, "-m", "homer.cli", "robot", "standin", "--camera-port", "0"]
    command += ["--base-port", str(free_port()), "--arm-port", str(free_port())]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    try:
        line = process.stdout.readline()
        assert "base server" in line and "arm server" in line and "cameras" not in line
    finally:
        process.terminate()
        process.wait(timeout=10)
