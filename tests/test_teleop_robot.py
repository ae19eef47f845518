"""``homer teleop --robot tidybot`` on the stand-in robot: the phone's messages become ``Track`` targets
of the WBC service in robot mode, observations come from the stand-in's cameras and ``Measure``, an
episode is recorded, base mode moves the base through the decoupled Track, and the robot holds when
teleop ends."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from homer.clients.teleop.app import TeleopApp
from homer.clients.teleop.config import TeleopConfig, TeleopRobotConfig
from homer.services.launcher import service_process
from homer_client.vocabulary import ObsKey

from homer_policy.data.store import open_dataset
from homer_robot import tidybot
from tests.robot_stack import assert_held, standin_robot
from tests.teleop_phone import Phone

pytestmark = pytest.mark.slow
AUTHKEY = "teleop-robot-test"


def wait_until(predicate, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def reached(displacement, target: list[float], tolerance: float, timeout_s: float = 15.0) -> np.ndarray:
    """``displacement()`` once every component is within ``tolerance`` of ``target`` (or at the
    timeout): on a loaded machine the stand-in robot lags the wall clock the phone streams by."""
    deadline = time.monotonic() + timeout_s
    while True:
        now = np.asarray(displacement(), dtype=float)
        if np.all(np.abs(now - target) < tolerance) or time.monotonic() > deadline:
            return now
        time.sleep(0.1)


def test_the_phone_drives_the_stand_in_robot_through_the_wbc_and_the_episode_is_recorded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, AUTHKEY)
    os.environ.setdefault("MUJOCO_GL", "egl")
    with standin_robot() as standin:
        with service_process("wbc", standin.wbc_arguments(), start_timeout_s=60.0) as wbc:
            robot = TeleopRobotConfig(wbc=wbc.address, cameras=standin.cameras(), crop="sim", track_timeout_s=2.0)
            config = TeleopConfig(
                task="cube",
                out=tmp_path / "demos",
                port=0,
                image_size=64,
                num_points=256,
                robot="tidybot",
                tidybot=robot,
            )
            with TeleopApp(config) as app:
                phone = Phone(app.urls()[0], "phone-a")
                try:
                    start = np.asarray(app.session.observation[ObsKey.EE_POSE_WORLD][:3]).copy()
                    phone.state("episode_started")
                    wait_until(lambda: app.session.recording, timeout_s=5.0)  # applied at the next period
                    # 8 cm forward (WebXR -z) over 1.5 s, then the finger lifts
                    phone.stream("arm", 1.5, lambda f: (0.0, 0.0, -0.08 * min(1.0, 1.5 * f)))
                    moved = reached(
                        lambda: app.session.observation[ObsKey.EE_POSE_WORLD][:2] - start[:2], [0.08, 0], 0.03
                    )
                    base_start = np.asarray(app.session.observation[ObsKey.BASE_POSE]).copy()
                    # base mode: 10 cm to the robot's left (WebXR -x), the decoupled Track's base target
                    phone.stream("base", 1.5, lambda f: (-0.10 * min(1.0, 1.5 * f), 0.0, 0.0))
                    base_moved = reached(
                        lambda: app.session.observation[ObsKey.BASE_POSE][:2] - base_start[:2], [0, 0.1], 0.03
                    )
                    phone.state("episode_ended")
                    wait_until(lambda: app.session.counts.episodes_recorded == 1, timeout_s=10.0)
                finally:
                    phone.close()
                # forward along the world's x (the base's heading at StartEpisode), within the robot's tracking
                assert moved[0] == pytest.approx(0.08, abs=0.03) and abs(moved[1]) < 0.03, moved
                assert base_moved[1] == pytest.approx(0.10, abs=0.03) and abs(base_moved[0]) < 0.03, base_moved
                assert app.session.counts.malformed == 0 and app.session.counts.silences >= 0
            assert_held(standin, duration_s=0.5, atol=1e-3)  # teleop ended: Stop held the robot
    dataset = open_dataset(tmp_path / "demos")
    assert len(dataset) == 1
    episode = dataset.episode(0)
    assert episode.attrs["source"] == "teleop" and episode.attrs["annotated"] is False
    assert episode.num_steps >= 15 and episode["rgb/base1"].shape[1:] == (64, 64, 3)
    targets = np.asarray(episode["action/ee_target_world"][:])
    assert targets[-1, 0] - targets[0, 0] == pytest.approx(0.08, abs=0.01)  # the commanded targets were recorded


def test_the_robot_needs_its_cameras_named(tmp_path: Path) -> None:
    config = TeleopConfig(task="cube", out=tmp_path / "demos", port=0, robot="tidybot")
    with pytest.raises(ValueError, match="--cameras"):
        TeleopApp(config)
