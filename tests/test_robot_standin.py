"""The stand-in robot serves tidybot2's base and arm protocol, reached through homer_robot.tidybot as the real robot is."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from homer.clients.robot.standin import StandinConfig, StandinServers

from homer_robot import frames, tidybot
from homer_wbc.robot_model import ARM_RETRACT_Q

AUTHKEY = "stand-in test key"
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def servers() -> Iterator[StandinServers]:
    standin = StandinServers(StandinConfig(base_port=0, arm_port=0), AUTHKEY.encode())  # port 0: free ports
    yield standin
    standin.close()


@pytest.fixture(scope="module")
def base(servers: StandinServers) -> tidybot.BaseProxy:
    return tidybot.connect_base(servers.addresses[0], AUTHKEY.encode())


@pytest.fixture(scope="module")
def arm(servers: StandinServers) -> tidybot.ArmProxy:
    return tidybot.connect_arm(servers.addresses[1], AUTHKEY.encode())


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _stream(send, seconds: float, period_s: float = 0.05) -> None:
    """Send a command every ``period_s`` (the robot holds still without one for 0.25 s)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        send()
        time.sleep(period_s)


def test_reset_then_get_state_has_tidybot2s_keys_and_shapes(base, arm) -> None:
    base.reset()
    arm.reset()
    base_state, arm_state = base.get_state(), arm.get_state()
    assert tuple(base_state) == tidybot.BASE_STATE_KEYS == ("base_pose",)
    assert tuple(arm_state) == tidybot.ARM_STATE_KEYS == ("arm_pos", "arm_quat", "gripper_pos")
    np.testing.assert_allclose(base_state["base_pose"], np.zeros(3), atol=1e-6)  # odometry zeroed by reset
    assert arm_state["arm_pos"].shape == (3,) and arm_state["gripper_pos"].shape == (1,)
    quat = arm_state["arm_quat"]
    assert quat.shape == (4,) and quat[3] >= 0.0 and np.linalg.norm(quat) == pytest.approx(1.0)
    # The retract pose, in the arm's base frame, is where tidybot2's own example puts it (x y z w order).
    np.testing.assert_allclose(arm_state["arm_pos"], [0.135, 0.002, 0.211], atol=0.01)
    np.testing.assert_allclose(quat, [0.706, 0.707, 0.029, 0.029], atol=0.01)
    np.testing.assert_allclose(frames.arm_q_to_model(arm.get_qpos(), ARM_RETRACT_Q), ARM_RETRACT_Q, atol=0.01)


def test_the_base_approaches_its_target_no_faster_than_the_velocity_limits_and_reaches_it(base) -> None:
    base.reset()
    target = np.array([1.2, -0.3, 2.0])  # long enough for x and theta to cruise at their limits
    samples: list[tuple[float, np.ndarray]] = []

    def send() -> None:
        base.execute_action(tidybot.base_action(target))
        before = time.monotonic()
        pose = base.get_state()["base_pose"]
        samples.append((0.5 * (before + time.monotonic()), pose))  # the call's midpoint

    _stream(send, seconds=4.5)
    times = np.array([t for t, _ in samples])
    poses = np.array([p for _, p in samples])
    window = 10  # speeds over ~0.5 s: a poll's jitter is a small part of it
    speeds = np.abs(poses[window:] - poses[:-window]) / (times[window:] - times[:-window])[:, None]
    assert np.all(speeds.max(axis=0) <= np.array(tidybot.BASE_MAX_VEL) * 1.1), speeds.max(axis=0)
    assert speeds[:, 0].max() > 0.4 and speeds[:, 2].max() > 1.2  # it did move at speed, not creep
    np.testing.assert_allclose(poses[-1], target, atol=0.01)


def test_the_base_holds_still_when_commands_stop(base) -> None:
    base.reset()
    _stream(lambda: base.execute_action(tidybot.base_action([1.0, 0.0, 0.0])), seconds=0.3)
    time.sleep(0.6)
    stopped = base.get_state()["base_pose"]
    time.sleep(0.3)
    np.testing.assert_allclose(base.get_state()["base_pose"], stopped, atol=2e-3)
    assert stopped[0] < 0.5  # far from the target it was never told to keep going to


def test_the_arm_tracks_joint_targets_sent_as_q_mod_2pi_and_reports_them_wrapped(arm) -> None:
    arm.reset()
    first = ARM_RETRACT_Q + np.array([0.3, 0.2, -0.3, 0.2, 0.4, -0.2, 1.2])  # joint 7 to 2.77 rad
    second = first + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # joint 7 on past pi, to 3.77 rad
    for target in (first, second):
        command = frames.model_q_to_arm_command(target)
        _stream(lambda: arm.execute_action(tidybot.arm_action(command, 0.0)), seconds=1.5)
        qpos = arm.get_qpos()
        assert np.all(qpos >= -np.pi) and np.all(qpos < np.pi)
        np.testing.assert_allclose(frames.arm_q_to_model(qpos, target), target, atol=0.02)
    assert arm.get_qpos()[6] == pytest.approx(second[6] - 2 * np.pi, abs=0.02)  # wrapped, not 3.77
    arm.reset()
    np.testing.assert_allclose(frames.arm_q_to_model(arm.get_qpos(), ARM_RETRACT_Q), ARM_RETRACT_Q, atol=0.02)


def test_the_gripper_follows_gripper_pos(arm) -> None:
    arm.reset()
    _stream(lambda: arm.execute_action(tidybot.arm_action(frames.model_q_to_arm_command(ARM_RETRACT_Q), 1.0)), 1.0)
    assert arm.get_state()["gripper_pos"][0] > 0.9
    arm.reset()  # opens it again
    assert arm.get_state()["gripper_pos"][0] < 0.1


def test_a_wrong_authkey_is_refused_and_the_servers_keep_serving(servers, base) -> None:
    for address in servers.addresses:
        with pytest.raises(ConnectionError, match="refused the authkey"):
            tidybot.connect_arm(address, b"not the key")
    assert tuple(base.get_state()) == ("base_pose",)
    assert tidybot.connect_arm(servers.addresses[1], AUTHKEY.encode()).get_qpos().shape == (7,)


def test_the_missing_environment_variable_gives_an_error_naming_it(monkeypatch) -> None:
    monkeypatch.delenv(tidybot.AUTHKEY_ENV, raising=False)
    with pytest.raises(RuntimeError, match="HOMER_RPC_AUTHKEY"):
        tidybot.authkey_from_env()
    with pytest.raises(RuntimeError, match="HOMER_RPC_AUTHKEY"):
        tidybot.connect_base(("127.0.0.1", _free_port()))
    assert tidybot.authkey_from_env({"HOMER_RPC_AUTHKEY": "abc"}) == b"abc"


def test_a_server_that_is_not_there_gives_an_error_naming_the_address() -> None:
    port = _free_port()
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        tidybot.connect_base(("127.0.0.1", port), b"key", timeout_s=2.0)


def test_a_server_that_never_answers_times_out_naming_the_address() -> None:
    with socket.socket() as silent:  # accepts TCP connections (the kernel's backlog) and says nothing
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        port = silent.getsockname()[1]
        start = time.monotonic()
        with pytest.raises(TimeoutError, match=f"127.0.0.1:{port}"):
            tidybot.connect_arm(("127.0.0.1", port), b"key", timeout_s=0.5)
        assert time.monotonic() - start < 2.0


def test_an_injected_arm_fault_raises_on_the_client_and_the_servers_keep_serving(arm, base) -> None:
    arm.reset()
    action = tidybot.arm_action(frames.model_q_to_arm_command(ARM_RETRACT_Q), 0.0)
    arm.inject_fault("once")
    with pytest.raises(RuntimeError, match="stand-in arm fault"):
        arm.execute_action(action)
    arm.execute_action(action)  # a one-off fault
    arm.inject_fault("until_reset")
    for _ in range(2):
        with pytest.raises(RuntimeError, match="stand-in arm fault"):
            arm.execute_action(action)
    assert tuple(base.get_state()) == ("base_pose",)
    arm.reset()  # clears faults, as tidybot2's reset does
    arm.execute_action(action)
    assert arm.get_qpos().shape == (7,)


def test_closing_the_stand_in_stops_its_servers_and_frees_the_ports() -> None:
    threads_before = set(threading.enumerate())
    standin = StandinServers(StandinConfig(base_port=0, arm_port=0), AUTHKEY.encode())
    assert standin.serving()
    base_address, arm_address = standin.addresses
    assert tidybot.connect_base(base_address, AUTHKEY.encode()).get_state()["base_pose"].shape == (3,)
    standin.close()
    assert not standin.serving()
    # no accept loop outlives its server (the stock one spins on the closed listener and starves the process)
    time.sleep(0.1)
    assert not [thread.name for thread in set(threading.enumerate()) - threads_before if "accepter" in thread.name]
    for address in (base_address, arm_address):
        with pytest.raises(ConnectionError, match=f"{address[0]}:{address[1]}"):
            tidybot.connect_arm(address, AUTHKEY.encode(), timeout_s=2.0)


def test_homer_robot_standin_serves_both_protocols_from_the_command_line() -> None:
    base_port, arm_port = _free_port(), _free_port()
    env = {**os.environ, tidybot.AUTHKEY_ENV: AUTHKEY, "MUJOCO_GL": "egl"}
    command = [sys.executable, "-m", "homer.cli", "robot", "standin", "--base-port", str(base_port)]
    command += ["--arm-port", str(arm_port), "--camera-port", "0"]  # no cameras: this test is about Base and Arm
    process = subprocess.Popen(command, env=env, cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert "stand-in robot" in process.stdout.readline()
        base = tidybot.connect_base(("127.0.0.1", base_port), AUTHKEY.encode())
        arm = tidybot.connect_arm(("127.0.0.1", arm_port), AUTHKEY.encode())
        base.reset()
        assert base.get_state()["base_pose"].shape == (3,)
        assert arm.get_qpos().shape == (7,)
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_the_command_refuses_to_start_without_the_authkey_in_the_environment() -> None:
    env = {key: value for key, value in os.environ.items() if key != tidybot.AUTHKEY_ENV}
    command = [sys.executable, "-m", "homer.cli", "robot", "standin", "--base-port", str(_free_port())]
    result = subprocess.run(command, env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "HOMER_RPC_AUTHKEY" in result.stderr
