"""Faults on the stand-in robot's real path, each ending with the robot held: the laptop killed, the
policy server killed, the arm server raising. A late dense chunk and a stale camera frame are
covered in tests/test_robot_run.py (``LateChunkTrimmer`` drops the late actions; a stale frame ends
the episode with Stop)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from homer.clients.robot.loop import RunReport
from homer.clients.robot.run import parse_config, run
from homer.services.launcher import ServiceFailed, launch_services
from homer.services.wbc.robot import HOLD_AFTER_PERIODS

from homer_robot import tidybot
from tests.robot_stack import SHIPPED_POLICY, Standin, assert_held, robot_state, run_arguments, standin_robot, wait_for

POLICY_ARGUMENTS = ["--policy", str(SHIPPED_POLICY), "--threads", "1"]
CONTROL_PERIOD_S = 0.1  # homer wbc serve's default --control-period-s, and homer run's 10 Hz
WATCHDOG_MARGIN_S = 0.5  # a watchdog tick, the last Track's age at the kill, a loaded 2-core machine


@pytest.fixture(autouse=True)
def _authkey(monkeypatch) -> None:
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, "standin-faults")


def _episode_started(log: list[str]) -> bool:
    return any("started (reset" in line for line in log)


def _wait_until_moving(standin: Standin, wbc_log: list[str]) -> None:
    """Until ``homer run``'s episode has started and the robot has moved (mid-episode)."""
    wait_for(lambda: _episode_started(wbc_log), 90.0, "homer run starts its episode")
    start = robot_state(standin)
    wait_for(lambda: np.abs(robot_state(standin) - start).max() > 0.02, 30.0, "the robot moves", poll_s=0.1)


def _run_in_thread(argv: list[str]) -> tuple[threading.Thread, dict[str, RunReport]]:
    result: dict[str, RunReport] = {}
    thread = threading.Thread(target=lambda: result.setdefault("report", run(parse_config(argv))), daemon=True)
    thread.start()
    return thread, result


@pytest.mark.slow
def test_killing_the_laptop_mid_episode_leaves_the_robot_held_by_the_wbc_watchdog_within_its_periods() -> None:
    with standin_robot() as standin:
        with launch_services(POLICY_ARGUMENTS, wbc_arguments=standin.wbc_arguments()) as services:
            wbc_log = services.processes["wbc"].log
            argv = run_arguments(
                standin, services.address("wbc"), services.address("policy"), services.address("keypoints"), 600
            )
            laptop = subprocess.Popen(
                [sys.executable, "-m", "homer.cli", "run", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            try:
                _wait_until_moving(standin, wbc_log)
                holds_before = sum("holding the robot: no Track" in line for line in wbc_log)
                laptop.kill()  # SIGKILL: no Stop, no clean-up
                laptop.wait(timeout=10)
                held_after_s = wait_for(
                    lambda: sum("holding the robot: no Track" in line for line in wbc_log) > holds_before,
                    5.0,
                    "the WBC's watchdog holds the robot",
                    poll_s=0.005,
                )
                assert held_after_s < HOLD_AFTER_PERIODS * CONTROL_PERIOD_S + WATCHDOG_MARGIN_S
                assert_held(standin)
            finally:
                if laptop.poll() is None:
                    laptop.kill()
                    laptop.wait(timeout=10)


@pytest.mark.slow
def test_killing_the_policy_server_mid_episode_ends_it_with_an_error_naming_the_policy_server_and_holds() -> None:
    """``homer run`` retries the unreachable policy server for its retry deadline (10 s; the WBC's
    watchdog holds the robot meanwhile), then ends the episode with that error and calls Stop."""
    with standin_robot() as standin:
        with pytest.raises(ServiceFailed, match="policy: exited with code -9"):  # killed, as it should be
            with launch_services(POLICY_ARGUMENTS, wbc_arguments=standin.wbc_arguments()) as services:
                wbc_log, policy = services.processes["wbc"].log, services.processes["policy"]
                argv = run_arguments(
                    standin, services.address("wbc"), policy.address, services.address("keypoints"), 600
                )
                thread, result = _run_in_thread([*argv, "--timeout-s", "3"])
                _wait_until_moving(standin, wbc_log)
                policy.process.kill()
                thread.join(timeout=60)
                report = result["report"]
                assert report.ended == "error" and f"policy service at {policy.address}" in report.error
                assert report.held  # homer run's Stop answered
                assert any("holding the robot: Stop" in line for line in wbc_log)
                assert_held(standin)


@pytest.mark.slow
def test_an_arm_server_fault_mid_episode_is_reported_by_the_wbc_and_ends_the_episode_with_the_robot_held() -> None:
    """The loop does not retry a failed Track: the WBC holds the robot and says which server failed,
    ``homer run`` ends the episode with that error and calls Stop (which holds again)."""
    with standin_robot() as standin:
        with launch_services(POLICY_ARGUMENTS, wbc_arguments=standin.wbc_arguments()) as services:
            wbc_log = services.processes["wbc"].log
            argv = run_arguments(
                standin, services.address("wbc"), services.address("policy"), services.address("keypoints"), 600
            )
            thread, result = _run_in_thread(argv)
            _wait_until_moving(standin, wbc_log)
            standin.arm().inject_fault("once")
            thread.join(timeout=60)
            report = result["report"]
            assert report.ended == "error" and "Track failed with INTERNAL" in report.error
            assert f"arm server at 127.0.0.1:{standin.arm_port}" in report.error
            assert "stand-in arm fault" in report.error
            assert any("holding the robot: Track failed" in line for line in wbc_log)
            assert report.held
            time.sleep(0.2)
            assert_held(standin)
