"""``homer run`` end to end on the stand-in robot: the real robot's whole path, with the MuJoCo TidyBot++
behind tidybot2's servers and its rendered cameras."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from homer.clients.robot.run import parse_config, run
from homer.services.launcher import launch_services
from homer_client.channel import ServiceError
from homer_client.wbc import WbcClient

from homer_policy.data.store import open_dataset
from homer_robot import tidybot

CAMERAS = ("base1", "base2", "wrist")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_homer_run_drives_the_stand_in_robot_with_the_shipped_policy_and_leaves_it_held(tmp_path, monkeypatch) -> None:
    """The whole real path: stand-in base/arm servers and cameras, ``homer wbc serve --robot tidybot``,
    the policy server with ``cube_cond_cpu``, the colour keypoint server, and ``homer run``."""
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, "standin-e2e")
    base_port, arm_port, camera_port = _free_port(), _free_port(), _free_port()
    standin = subprocess.Popen(
        [sys.executable, "-m", "homer.cli", "robot", "standin", "--task", "cube"]
        + ["--base-port", str(base_port), "--arm-port", str(arm_port), "--camera-port", str(camera_port)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert "stand-in robot" in standin.stdout.readline()
        robot = [
            "--robot",
            "tidybot",
            "--base-server",
            f"127.0.0.1:{base_port}",
            "--arm-server",
            f"127.0.0.1:{arm_port}",
        ]
        policy = str(Path(__file__).parents[1] / "homer_policy" / "pretrained" / "cube_cond_cpu")
        with launch_services(["--policy", policy, "--threads", "1"], wbc_arguments=robot) as services:
            cameras = ",".join(f"{cam}=standin:{camera_port}" for cam in CAMERAS)
            config = parse_config(
                [
                    "--robot",
                    "tidybot",
                    "--task",
                    "cube",
                    "--prompt",
                    "green cube",
                    "--cameras",
                    cameras,
                    "--crop",
                    "sim",
                ]
                + ["--wbc", services.address("wbc"), "--policy-server", services.address("policy")]
                + ["--keypoints", services.address("keypoints"), "--max-steps", "40", "--out", str(tmp_path / "data")]
            )
            report = run(config)
            assert report.error == "" and report.ended in ("max_steps", "terminated") and report.held
            assert report.steps >= 1 and report.salient_points  # HoMeR-Cond asked the keypoint server
            with WbcClient(services.address("wbc")) as wbc:  # held: Track is refused until the next episode
                with pytest.raises(ServiceError, match="stopped by Stop"):
                    wbc.track(report.episode_id, [0.5, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], 0.0)
            arm = tidybot.connect_arm(("127.0.0.1", arm_port))
            before = np.asarray(arm.get_qpos())
            time.sleep(0.3)
            np.testing.assert_allclose(arm.get_qpos(), before, atol=1e-3)  # the arm stays where it was held
        assert open_dataset(tmp_path / "data").episode(0).num_steps == report.steps
    finally:
        standin.terminate()
        standin.wait(timeout=10)
