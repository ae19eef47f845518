"""``homer wbc serve --robot tidybot``: a real server process driving tidybot2-protocol base and arm servers.

First against small recording fakes served by ``multiprocessing.managers`` on loopback with an
authkey (tidybot2's method names and dict keys; their measured state is what the test sets, so each
command the WBC sends is checked exactly), then against the MuJoCo stand-in robot end to end.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from multiprocessing.managers import BaseManager

import grpc
import numpy as np
import pytest
from homer.clients.robot.standin import StandinConfig, StandinServers
from homer.services.launcher import service_process
from homer.services.server import build_server
from homer.services.wbc.cli import WbcServeConfig, run_serve
from homer.services.wbc.robot import Link, RobotConfig, TidybotServicer, loopback_address
from homer.services.wbc.server import SERVICE_NAME, WholeBodyControllerServicer, add_to_server, controller_factory
from homer_client.channel import ServiceError
from homer_client.wbc import WbcClient

from homer_robot import frames, tidybot
from homer_robot.tidybot import AUTHKEY_ENV, StoppableServer, stoppable_server
from homer_wbc.controller import WholeBodyController
from homer_wbc.robot_model import ARM_RETRACT_Q, TIDYBOT_ARM_MOUNT, load_robot_model

AUTHKEY = "test-rpc-authkey"
PERIOD_S = 0.1


class FakeBase:
    """tidybot2's ``Base``: ``base_pose`` is what the test sets; every action is recorded."""

    def __init__(self) -> None:
        self.base_pose = np.array([1.0, 0.5, 0.3])
        self.actions: list[np.ndarray] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1
        self.base_pose = np.zeros(3)

    def execute_action(self, action: dict) -> None:
        self.actions.append(np.array(action["base_pose"], dtype=float))

    def get_state(self) -> dict:
        return {"base_pose": self.base_pose.copy()}

    def close(self) -> None:
        pass


class FakeArm:
    """tidybot2's ``Arm`` with HoMeR's ``arm_qpos``; ``fail_next`` makes the next action raise."""

    def __init__(self) -> None:
        self.q = frames.wrap_to_pi(ARM_RETRACT_Q)
        self.gripper_pos = 0.0
        self.actions: list[tuple[np.ndarray, float]] = []
        self.fail_next = False

    def reset(self) -> None:
        self.q = frames.wrap_to_pi(ARM_RETRACT_Q)

    def execute_action(self, action: dict) -> None:
        if self.fail_next:
            self.fail_next = False
            raise RuntimeError("arm fault: joint 4 following error")
        self.actions.append((np.array(action["arm_qpos"], dtype=float), float(action["gripper_pos"][0])))

    def get_qpos(self) -> np.ndarray:
        return self.q.copy()

    def get_state(self) -> dict:
        return {"arm_pos": np.zeros(3), "arm_quat": np.array([0.0, 0.0, 0.0, 1.0]), "gripper_pos": np.array([0.0])}

    def close(self) -> None:
        pass


def _serve_one(type_name: str, instance: object) -> tuple[str, int]:
    class Manager(BaseManager):
        pass

    Manager.register(type_name, callable=lambda **kwargs: instance)  # every client gets the one instance
    server = stoppable_server(Manager(address=("127.0.0.1", 0), authkey=AUTHKEY.encode()))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    _SERVERS.append(server)
    return server.address


_SERVERS: list[StoppableServer] = []


@pytest.fixture(scope="module", autouse=True)
def _stop_fake_servers() -> Iterator[None]:
    yield
    for server in _SERVERS:
        server.stop()
    _SERVERS.clear()


@pytest.fixture(scope="module")
def robot() -> tuple[FakeBase, FakeArm, tuple[str, int], tuple[str, int]]:
    base, arm = FakeBase(), FakeArm()
    return base, arm, _serve_one("Base", base), _serve_one("Arm", arm)


@pytest.fixture(scope="module")
def wbc(robot) -> Iterator[WbcClient]:
    _, _, base_address, arm_address = robot
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(AUTHKEY_ENV, AUTHKEY)
        arguments = ["--robot", "tidybot", "--control-period-s", str(PERIOD_S)]
        arguments += [
            "--base-server",
            ":".join(map(str, base_address)),
            "--arm-server",
            ":".join(map(str, arm_address)),
        ]
        with service_process("wbc", arguments, start_timeout_s=60.0) as service:
            with WbcClient(service.address, retry_deadline_s=0.0) as client:
                yield client


@pytest.fixture(scope="module")
def controller() -> WholeBodyController:
    return WholeBodyController(load_robot_model(TIDYBOT_ARM_MOUNT))  # the model of `homer wbc serve --robot tidybot`


def _target_ahead(controller: WholeBodyController, ahead_m: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """An end-effector target ``ahead_m`` in front of the retract pose, in the episode's world frame."""
    position, quaternion = controller.ee_pose(np.concatenate([np.zeros(3), ARM_RETRACT_Q]))
    return position + np.array([ahead_m, 0.0, 0.0]), quaternion


def test_track_sends_joint_targets_within_the_limits_and_a_base_step_within_the_velocity_limits(
    robot, wbc, controller
) -> None:
    base, arm, _, _ = robot
    measured = wbc.start_episode("limits", reset=False)
    np.testing.assert_allclose(measured.base_pose_odom, base.base_pose)
    position, quaternion = _target_ahead(controller)
    result = wbc.track("limits", position, quaternion, gripper=1.0)

    step = controller.velocity_limit * controller.dt
    base_step = result.base_pose_odom_command - result.measured.base_pose_odom
    assert np.all(np.abs(base_step) <= step[:3] + 1e-9)
    assert np.linalg.norm(base_step[:2]) > 0.01, "a far target moves the base"
    heading = np.arctan2(base_step[1], base_step[0])
    assert abs(heading - base.base_pose[2]) < 0.2, "world x is where the base faced at episode start"
    assert np.all((result.arm_q_command >= 0.0) & (result.arm_q_command < 2 * np.pi))
    arm_q = frames.arm_q_to_model(result.arm_q_command, ARM_RETRACT_Q)
    assert np.all(np.abs(frames.wrap_to_pi(arm_q - result.measured.arm_q)) <= step[3:] + 1e-9)
    assert np.all((arm_q >= controller.lower[3:] - 1e-9) & (arm_q <= controller.upper[3:] + 1e-9))
    # What the servers received is what Track reports it sent.
    np.testing.assert_allclose(base.actions[-1], result.base_pose_odom_command)
    sent_q, sent_gripper = arm.actions[-1]
    np.testing.assert_allclose(sent_q, result.arm_q_command)
    np.testing.assert_allclose(sent_q, np.mod(sent_q, 2 * np.pi))
    assert sent_gripper == result.gripper_command == 1.0


def test_a_decoupled_track_steps_the_base_toward_its_target_and_solves_the_arm_around_that_step(
    robot, wbc, controller
) -> None:
    base, _, _, _ = robot
    measured = wbc.start_episode("decoupled", reset=False)
    position, quaternion = _target_ahead(controller, ahead_m=0.0)  # the arm where it is
    world_target = np.array([0.0, 1.0, 0.5])  # 1 m to the left of the episode's start, turned 0.5 rad
    result = wbc.track("decoupled", position, quaternion, 0.0, mode="arm_only", base_target_world=world_target)
    step = controller.velocity_limit[:3] * controller.dt
    base_step = result.base_pose_odom_command - measured.base_pose_odom
    world_step = frames.planar_pose_to_matrix([0, 0, measured.base_pose_odom[2]])[:3, :3].T @ base_step
    # every axis toward the target by exactly its bound (the target is further than one step), in the world
    np.testing.assert_allclose(world_step[:2], [0.0, step[1]], atol=1e-9)
    assert world_step[2] == pytest.approx(step[2], abs=1e-9)
    with pytest.raises(ServiceError, match="control_mode must be ARM_ONLY"):
        wbc.track("decoupled", position, quaternion, 0.0, mode="whole_body", base_target_world=world_target)
    with pytest.raises(ServiceError, match="base_target_world"):
        wbc.track("decoupled", position, quaternion, 0.0, mode="arm_only", base_target_world=[0.0, np.nan, 0.0])
    np.testing.assert_allclose(base.actions[-1], result.base_pose_odom_command)  # the refused ones sent nothing


def test_silence_for_more_than_two_and_a_half_periods_holds_the_robot_at_its_measured_state(
    robot, wbc, controller
) -> None:
    base, arm, _, _ = robot
    wbc.start_episode("silence", reset=False)
    wbc.track("silence", *_target_ahead(controller), gripper=1.0)
    base.base_pose = base.base_pose + np.array([0.03, 0.01, 0.02])  # the robot moved on
    arm.q = frames.wrap_to_pi(arm.q + 0.05)
    count = len(base.actions)
    time.sleep(1.5 * PERIOD_S)
    assert len(base.actions) == count, "no hold within 2.5 periods of the last Track"
    time.sleep(5.0 * PERIOD_S)
    assert len(base.actions) == count + 1, "one hold once the Tracks stop"
    np.testing.assert_allclose(base.actions[-1], base.base_pose)
    held_q, held_gripper = arm.actions[-1]
    np.testing.assert_allclose(held_q, np.mod(arm.q, 2 * np.pi))
    assert held_gripper == 1.0, "a hold keeps the last gripper command (the measured opening would let go)"


def test_measure_reads_the_robot_now_commands_nothing_and_does_not_keep_it_from_holding(robot, wbc, controller) -> None:
    base, arm, _, _ = robot
    wbc.start_episode("measure", reset=False)
    wbc.track("measure", *_target_ahead(controller), gripper=0.0)
    base.base_pose = base.base_pose + np.array([0.02, -0.01, 0.05])  # the robot moved since the Track
    arm.q = frames.wrap_to_pi(arm.q + 0.03)
    count = len(base.actions), len(arm.actions)
    measured = wbc.measure()
    np.testing.assert_allclose(measured.base_pose_odom, base.base_pose)
    np.testing.assert_allclose(measured.arm_q, arm.q)
    assert (len(base.actions), len(arm.actions)) == count, "Measure sends no command"
    for _ in range(10):  # Measures alone for 5 periods: the watchdog still holds (it checks once a period)
        wbc.measure()
        time.sleep(0.5 * PERIOD_S)
    assert len(base.actions) == count[0] + 1
    np.testing.assert_allclose(base.actions[-1], base.base_pose)


def test_an_arm_server_error_is_reported_and_holds_the_robot_and_the_server_keeps_serving(
    robot, wbc, controller
) -> None:
    base, arm, _, _ = robot
    wbc.start_episode("fault", reset=False)
    arm.fail_next = True
    with pytest.raises(ServiceError) as raised:
        wbc.track("fault", *_target_ahead(controller), gripper=0.0)
    assert raised.value.code() == grpc.StatusCode.INTERNAL
    assert "arm server" in raised.value.details() and "following error" in raised.value.details()
    np.testing.assert_allclose(base.actions[-1], base.base_pose)  # held
    np.testing.assert_allclose(arm.actions[-1][0], np.mod(arm.q, 2 * np.pi))
    result = wbc.track("fault", *_target_ahead(controller), gripper=0.0)
    np.testing.assert_allclose(arm.actions[-1][0], result.arm_q_command)


def test_stop_holds_and_track_is_refused_naming_stop_until_the_next_episode(robot, wbc, controller) -> None:
    base, arm, _, _ = robot
    wbc.start_episode("stop", reset=False)
    wbc.track("stop", *_target_ahead(controller), gripper=0.0)
    held = wbc.stop("operator pressed stop")
    np.testing.assert_allclose(base.actions[-1], held.base_pose_odom)
    np.testing.assert_allclose(arm.actions[-1][0], np.mod(held.arm_q, 2 * np.pi))
    with pytest.raises(ServiceError) as raised:
        wbc.track("stop", *_target_ahead(controller), gripper=0.0)
    assert raised.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "Stop" in raised.value.details() and "operator pressed stop" in raised.value.details()
    measured = wbc.start_episode("after-stop", reset=True)
    assert base.resets == 1 and np.allclose(measured.base_pose_odom, 0.0)
    wbc.track("after-stop", *_target_ahead(controller), gripper=0.0)
    with pytest.raises(ServiceError) as raised:
        wbc.track("stop", *_target_ahead(controller), gripper=0.0)
    assert raised.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "after-stop" in raised.value.details()


def test_the_robot_servers_must_be_on_this_computer() -> None:
    assert loopback_address("127.0.0.1:50000", "--base-server") == ("127.0.0.1", 50000)
    assert loopback_address("localhost:50001", "--arm-server") == ("localhost", 50001)
    with pytest.raises(ValueError, match="loopback"):
        loopback_address("192.168.1.10:50000", "--base-server")
    with pytest.raises(ValueError, match="HOST:PORT"):
        loopback_address("50000", "--base-server")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_an_unreachable_base_server_answers_unavailable_naming_it_and_the_server_keeps_serving() -> None:
    dead = ("127.0.0.1", _free_port())
    servicer = TidybotServicer(
        controller_factory(load_robot_model()),
        Link("base", dead, lambda address: tidybot.connect_base(address, b"key")),
        Link("arm", dead, lambda address: tidybot.connect_arm(address, b"key")),
        control_period_s=PERIOD_S,
        max_target_distance_m=3.0,
    )
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    try:
        with WbcClient(running.address, retry_deadline_s=0.0) as client:
            with pytest.raises(ServiceError) as raised:
                client.start_episode("no robot")
            assert raised.value.code() == grpc.StatusCode.UNAVAILABLE
            assert f"base server at 127.0.0.1:{dead[1]}" in raised.value.details()
            assert client.info().joint_names  # still serving
    finally:
        running.stop(grace=None)
        servicer.close()


def test_a_simulation_server_does_not_drive_a_robot() -> None:
    running = build_server(
        [add_to_server(WholeBodyControllerServicer(controller_factory(load_robot_model())))], [SERVICE_NAME], port=0
    )
    try:
        with WbcClient(running.address, retry_deadline_s=0.0) as client:
            with pytest.raises(ServiceError) as raised:
                client.track("episode", np.array([0.5, 0.0, 0.5]), np.array([1.0, 0.0, 0.0, 0.0]), gripper=0.0)
            assert raised.value.code() == grpc.StatusCode.UNIMPLEMENTED
    finally:
        running.stop(grace=None)


def test_serving_the_robot_without_the_authkey_in_the_environment_exits_2(monkeypatch, capsys) -> None:
    monkeypatch.delenv(AUTHKEY_ENV, raising=False)
    assert run_serve(WbcServeConfig(robot=RobotConfig(robot="tidybot"))) == 2
    assert AUTHKEY_ENV in capsys.readouterr().err


# Against the stand-in robot (``homer robot standin``: tidybot2's servers over the project's MuJoCo robot).


@pytest.fixture(scope="module")
def standin() -> Iterator[StandinServers]:
    servers = StandinServers(StandinConfig(base_port=0, arm_port=0), AUTHKEY.encode())  # free ports
    yield servers
    servers.close()


@pytest.fixture(scope="module")
def standin_wbc(standin) -> Iterator[WbcClient]:
    base_address, arm_address = standin.addresses
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(AUTHKEY_ENV, AUTHKEY)
        arguments = ["--robot", "tidybot", "--base-server", ":".join(map(str, base_address))]
        arguments += ["--arm-server", ":".join(map(str, arm_address))]
        with service_process("wbc", arguments, start_timeout_s=60.0) as service:
            with WbcClient(service.address, retry_deadline_s=0.0) as client:
                yield client


def _ee_position(controller: WholeBodyController, measured, world_from_odom: np.ndarray) -> np.ndarray:
    base_pose_world = frames.base_pose_world_from_odom(measured.base_pose_odom, world_from_odom)
    q = np.concatenate([base_pose_world, frames.arm_q_to_model(measured.arm_q, ARM_RETRACT_Q)])
    return controller.ee_pose(q)[0]


def test_tracking_at_ten_hertz_brings_the_stand_in_robots_end_effector_to_the_target(standin_wbc, controller) -> None:
    start = standin_wbc.start_episode("stand-in", reset=True)
    world_from_odom = frames.world_from_odom_at_episode_start(start.base_pose_odom)
    start_position = _ee_position(controller, start, world_from_odom)
    _, quaternion = _target_ahead(controller, 0.0)
    target = start_position + np.array([0.3, 0.1, 0.05])
    for _ in range(30):
        begun = time.monotonic()
        result = standin_wbc.track("stand-in", target, quaternion, gripper=0.0)
        time.sleep(max(0.0, PERIOD_S - (time.monotonic() - begun)))
    reached = _ee_position(controller, standin_wbc.track("stand-in", target, quaternion, 0.0).measured, world_from_odom)
    assert np.linalg.norm(reached - target) < 0.01, f"end effector at {reached}, target {target}"
    assert np.linalg.norm(result.measured.base_pose_odom[:2]) > 0.05, "whole-body mode moved the base"


def test_a_stand_in_arm_fault_is_reported_naming_the_arm_server_and_the_next_track_is_served(
    standin, standin_wbc, controller
) -> None:
    standin_wbc.start_episode("fault", reset=True)
    arm = tidybot.connect_arm(standin.addresses[1], AUTHKEY.encode())
    arm.inject_fault("once")
    target = _target_ahead(controller, 0.1)
    with pytest.raises(ServiceError) as raised:
        standin_wbc.track("fault", *target, gripper=0.0)
    assert raised.value.code() == grpc.StatusCode.INTERNAL
    assert "arm server" in raised.value.details() and "stand-in arm fault" in raised.value.details()
    result = standin_wbc.track("fault", *target, gripper=0.0)
    assert result.arm_q_command.shape == (7,)
