"""``homer robot replay`` against the stand-in robot and ``homer wbc serve --robot tidybot``.

The episode is written with the dataset writer under the keys ``homer run`` records (commanded
target, gripper, mode, segment, observation times); replay must send every target in order between
``StartEpisode`` and ``Stop``, and leave the robot held.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from homer.clients.robot.observe import RobotKinematics
from homer.clients.robot.replay import ReplayConfig, replay
from homer.clients.robot.standin import StandinConfig, StandinServers
from homer.services.launcher import service_process
from homer_client.channel import ServiceError
from homer_client.vocabulary import ObsKey
from homer_client.wbc import WbcClient

from homer.cli import main
from homer_policy.data.store import DatasetWriter
from homer_robot import tidybot
from homer_robot.tidybot import AUTHKEY_ENV
from homer_wbc.robot_model import RETRACT_Q

AUTHKEY = "test-replay-authkey"
STEPS = 8
HZ = 10.0


def _observation(ee_pose_world: np.ndarray) -> dict:
    """A step's observation with the recorded end effector ``ee_pose_world`` (images: one tiny camera)."""
    return {
        ObsKey.RGB: {"base1": np.zeros((8, 8, 3), np.uint8)},
        ObsKey.DEPTH: {"base1": np.ones((8, 8), np.float32)},
        ObsKey.INTRINSICS: {"base1": np.eye(3)},
        ObsKey.WORLD_FROM_CAMERA: {"base1": np.eye(4)},
        ObsKey.POINT_CLOUD: np.zeros((16, 6), np.float32),
        ObsKey.EE_POSE_WORLD: ee_pose_world,
        ObsKey.EE_POSE_BASE: ee_pose_world,
        ObsKey.BASE_POSE: np.zeros(3),
        ObsKey.Q: RETRACT_Q.copy(),
        ObsKey.GRIPPER_OPENING: 0.0,
    }


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    """A dataset with one episode of 8 targets stepping 1 cm forward of the retract pose, at 10 Hz."""
    kinematics = RobotKinematics()
    kinematics.update(RETRACT_Q)
    start = kinematics.ee_pose_world()
    targets = np.stack([np.concatenate([start[:3] + [0.01 * (k + 1), 0.0, 0.0], start[3:]]) for k in range(STEPS)])
    grippers = np.array([0.0] * (STEPS // 2) + [1.0] * (STEPS - STEPS // 2))
    path = tmp_path_factory.mktemp("replay") / "data"
    writer = DatasetWriter(path, cameras=("base1",), image_size=(8, 8), control_hz=HZ, num_points=16)
    attrs = {"episode_id": "cube-recorded", "robot": "tidybot", "observed_at_s": [k / HZ for k in range(STEPS)]}
    with writer.episode("cube", 0, attrs) as recorder:
        for k in range(STEPS):
            ee = start if k == 0 else targets[k - 1]  # the robot was where the last target sent it
            action = {"ee_target_world": targets[k], "gripper": grippers[k], "mode": "dense", "segment": 0}
            recorder.add_step(_observation(ee), action)
    return path, targets, grippers


@pytest.fixture(scope="module")
def wbc_address() -> Iterator[tuple[str, tuple[str, int]]]:
    """``homer wbc serve --robot tidybot`` on the stand-in's base and arm servers; its address, the arm's."""
    servers = StandinServers(StandinConfig(base_port=0, arm_port=0), AUTHKEY.encode())
    try:
        base_address, arm_address = servers.addresses
        with pytest.MonkeyPatch.context() as patch:
            patch.setenv(AUTHKEY_ENV, AUTHKEY)
            arguments = ["--robot", "tidybot", "--base-server", ":".join(map(str, base_address))]
            arguments += ["--arm-server", ":".join(map(str, arm_address))]
            with service_process("wbc", arguments, start_timeout_s=60.0) as service:
                yield service.address, arm_address
    finally:
        servers.close()


class RecordingWbc:
    """A ``WbcClient`` that remembers each call, in order."""

    def __init__(self, client: WbcClient) -> None:
        self.client, self.calls = client, []

    def start_episode(self, episode_id: str, reset: bool = False, timeout_s: float = 60.0):
        self.calls.append(("start_episode", episode_id))
        return self.client.start_episode(episode_id, reset=reset, timeout_s=timeout_s)

    def track(self, episode_id, position, quaternion, gripper, mode="whole_body"):
        self.calls.append(("track", np.concatenate([position, quaternion]), gripper))
        return self.client.track(episode_id, position, quaternion, gripper, mode)

    def stop(self, reason: str = ""):
        self.calls.append(("stop", reason))
        return self.client.stop(reason)


def test_replay_sends_every_recorded_target_in_order_between_start_and_stop_and_the_robot_holds(
    recorded, wbc_address
) -> None:
    path, targets, grippers = recorded
    address, arm_address = wbc_address
    with WbcClient(address, retry_deadline_s=0.0) as client:
        wbc = RecordingWbc(client)
        begun = time.monotonic()
        report = replay(ReplayConfig(dataset=path), wbc)
        took_s = time.monotonic() - begun
        assert report.error == "" and report.ended == "done" and report.held
        assert report.sent == report.recorded_steps == STEPS
        assert [call[0] for call in wbc.calls] == ["start_episode"] + ["track"] * STEPS + ["stop"]
        np.testing.assert_allclose(np.stack([call[1] for call in wbc.calls[1:-1]]), targets, atol=1e-12)
        np.testing.assert_allclose([call[2] for call in wbc.calls[1:-1]], grippers)
        assert took_s >= (STEPS - 1) / HZ, "the targets go out at the recorded rate, not at once"
        assert np.isfinite(report.max_position_error_m) and report.max_position_error_m < 0.1
        with pytest.raises(ServiceError, match="stopped by Stop"):  # held: Track refused until the next episode
            client.track(report.episode_id, targets[-1, :3], targets[-1, 3:], 0.0)
    arm = tidybot.connect_arm(arm_address, AUTHKEY.encode())
    before = np.asarray(arm.get_qpos())
    time.sleep(0.3)
    np.testing.assert_allclose(arm.get_qpos(), before, atol=1e-3)  # the arm stays where it was held


def test_homer_robot_replay_prints_each_step_and_a_summary_of_the_largest_error(
    recorded, wbc_address, capsys, monkeypatch
) -> None:
    path, targets, _ = recorded
    address, _ = wbc_address
    monkeypatch.delenv("HOMER_TOKEN", raising=False)
    assert main(["robot", "replay", str(path), "--wbc", address, "--speed", "2", "--json-lines"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    steps, summary = lines[:-1], lines[-1]
    assert [step["step"] for step in steps] == list(range(STEPS))
    np.testing.assert_allclose([step["sent"]["position"] for step in steps], targets[:, :3], atol=1e-6)
    errors = [step["position_error_m"] for step in steps]
    assert len(errors) == STEPS and all(error is not None for error in errors)
    assert summary["max_position_error_m"] >= max(errors) - 1e-6  # also the start's error
    assert summary["held"] and summary["sent"] == STEPS and summary["episode_id"] == "replay-cube-recorded"


def test_homer_robot_replay_refuses_a_missing_dataset_with_exit_status_2(tmp_path, capsys) -> None:
    assert main(["robot", "replay", str(tmp_path / "none")]) == 2
    assert "no dataset" in capsys.readouterr().err
