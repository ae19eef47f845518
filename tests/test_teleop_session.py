"""The session's rules on a clock the test sets and a sink that records what it is sent; the
simulator's action forms; the command's certificate and error paths."""

from __future__ import annotations

import ssl
from pathlib import Path

import numpy as np
import pytest
from homer.clients.teleop.app import served_hosts, tls_context
from homer.clients.teleop.mapping import Targets
from homer.clients.teleop.session import SessionConfig, TeleopSession
from homer.clients.teleop.sink import simulator_action
from homer_client.vocabulary import ObsKey

from homer.cli import main

EE_START = np.array([0.5, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0])


class FakeSink:
    """Observes a robot that is wherever it was last sent."""

    control = "whole_body"
    task_name = "cube"
    prompt = "green cube"

    def __init__(self) -> None:
        self.success = False
        self.sent: list[Targets] = []
        self.resets: list[int] = []

    def _obs(self, ee, base, gripper):
        return {ObsKey.EE_POSE_WORLD: ee, ObsKey.BASE_POSE: base, ObsKey.GRIPPER_OPENING: gripper}

    def reset(self, seed: int):
        self.resets.append(seed)
        self.current = self._obs(EE_START.copy(), np.zeros(3), 0.0)
        return self.current

    def observe(self):
        return self.current

    def step(self, targets: Targets) -> None:
        self.sent.append(targets)
        self.current = self._obs(targets.ee_target_world, targets.base_target_world, targets.gripper)

    def close(self) -> None:
        pass


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def arm(timestamp: float, z: float = 0.0, device: str = "phone") -> dict:
    return {
        "timestamp": timestamp,
        "device_id": device,
        "teleop_mode": "arm",
        "position": {"x": 0.0, "y": 0.0, "z": z},
        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
        "gripper_delta": 0.0,
    }


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def session(clock: Clock) -> TeleopSession:
    running = TeleopSession(FakeSink(), writer=None, config=SessionConfig(), clock=clock)  # type: ignore[arg-type]
    running.tick()  # builds the scene
    return running


def test_a_stale_message_is_dropped_per_device_and_counted(session: TeleopSession) -> None:
    for t in range(4):
        session.receive(arm(1000.0 + t, z=-0.01 * t))
    x = session.targets().ee_target_world[0]
    assert x == pytest.approx(0.5 + 0.01)  # touch-down at t=2, moved by t=3
    session.receive(arm(999.0, z=-0.5))  # older than the last accepted from "phone"
    assert session.counts.stale == 1 and session.targets().ee_target_world[0] == x
    session.receive({"timestamp": 5.0, "device_id": "other"})  # another device has its own clock
    assert session.counts.stale == 1 and session.counts.accepted == 5


def test_malformed_messages_are_logged_once_each(session: TeleopSession, caplog: pytest.LogCaptureFixture) -> None:
    for _ in range(3):
        session.receive({"timestamp": 1.0, "device_id": "phone", "teleop_mode": "wave"})
    assert session.counts.malformed == 3
    logged = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert len(logged) == 1 and "teleop_mode" in logged[0].getMessage()


def test_silence_lifts_every_finger_and_the_targets_hold(session: TeleopSession, clock: Clock) -> None:
    for t in range(4):
        session.receive(arm(1000.0 + t, z=-0.01 * t))
    session.tick()
    assert session.targets().enabled
    clock.now += 0.2
    session.tick()
    assert session.targets().enabled and session.counts.silences == 0
    clock.now += 0.1  # 300 ms since the last message
    held = session.tick()
    assert not held.enabled and session.counts.silences == 1
    assert session.sink.sent[-1].ee_target_world[0] == pytest.approx(0.51)  # type: ignore[attr-defined]


def test_latency_runs_from_a_message_to_the_step_that_sends_it(session: TeleopSession, clock: Clock) -> None:
    for t in range(3):
        session.receive(arm(1000.0 + t))
    clock.now += 0.03
    session.receive(arm(1004.0, z=-0.02))
    clock.now += 0.05
    session.tick()
    assert list(session.latencies_s) == [pytest.approx(0.05)]


def test_reset_env_moves_to_the_next_seed() -> None:
    sink = FakeSink()
    session = TeleopSession(sink, writer=None, config=SessionConfig(seed_start=7))  # type: ignore[arg-type]
    session.tick()
    session.receive({"timestamp": 1.0, "state_update": "reset_env"})
    session.tick()
    assert sink.resets == [7, 8] and session.seed == 8


def test_the_simulator_gets_whole_body_or_decoupled_actions() -> None:
    still = Targets(EE_START, np.array([1.0, 2.0, 0.5]), 0.3, base_driven=False, enabled=True)
    driving = Targets(EE_START, np.array([1.0, 2.0, 0.5]), 0.3, base_driven=True, enabled=True)
    assert set(simulator_action(still, "whole_body")) == {"ee_target_world", "gripper", "wbc_mode"}
    assert simulator_action(still, "whole_body")["wbc_mode"] == "whole_body"
    assert set(simulator_action(driving, "whole_body")) == {"base_target", "ee_target_world", "gripper"}
    action = simulator_action(still, "base_arm")  # the base holds its target in arm mode
    np.testing.assert_allclose(action["base_target"], [1.0, 2.0, 0.5])


def test_https_writes_a_certificate_for_the_served_addresses_and_reuses_it(tmp_path: Path) -> None:
    hosts = served_hosts("0.0.0.0")
    assert hosts[:2] == ["localhost", "127.0.0.1"]
    assert isinstance(tls_context(tmp_path, hosts), ssl.SSLContext)
    written = (tmp_path / "teleop.crt").read_bytes()
    tls_context(tmp_path, hosts)
    assert (tmp_path / "teleop.crt").read_bytes() == written  # kept
    tls_context(tmp_path, [*hosts, "10.9.8.7"])
    assert (tmp_path / "teleop.crt").read_bytes() != written  # a new address: written afresh
    assert served_hosts("192.168.1.5") == ["localhost", "127.0.0.1", "192.168.1.5"]


def test_the_command_refuses_a_dataset_path_that_is_a_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    not_a_dataset = tmp_path / "file"
    not_a_dataset.write_text("x")
    code = main(["teleop", "--task", "cube", "--out", str(not_a_dataset), "--port", "0", "--image-size", "32"])
    assert code == 2 and "not a directory" in capsys.readouterr().err
