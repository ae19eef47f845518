"""``homer teleop`` end to end: a Socket.IO client against the real server on a real port, stepping
the real simulator (cube task, small images) and recording into a real dataset."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from homer.clients.teleop.app import TeleopApp
from homer.clients.teleop.config import TeleopConfig
from homer_client.geometry import quat_from_axis_angle
from homer_client.vocabulary import ObsKey

from homer_policy.data.store import open_dataset
from tests.teleop_phone import RATE_HZ, Phone


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("teleop") / "demos"
    config = TeleopConfig(task="cube", out=out, port=0, image_size=64, num_points=128)
    with TeleopApp(config) as running:
        yield running


@pytest.fixture(scope="module")
def phone(app: TeleopApp):
    client = Phone(app.urls()[0], "phone-a")
    yield client
    client.close()


def ee_position(app: TeleopApp) -> np.ndarray:
    return np.asarray(app.session.observation[ObsKey.EE_POSE_WORLD][:3]).copy()


def base_pose(app: TeleopApp) -> np.ndarray:
    return np.asarray(app.session.observation[ObsKey.BASE_POSE]).copy()


def settle(seconds: float = 0.6) -> None:
    time.sleep(seconds)


def wait_until(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_the_echo_returns_each_timestamp(phone: Phone) -> None:
    stamp = time.time() * 1000
    phone.send({"timestamp": stamp, "device_id": phone.device_id})
    wait_until(lambda: stamp in phone.echoes)


def test_arm_mode_moves_the_end_effector_in_the_commanded_direction(app: TeleopApp, phone: Phone) -> None:
    before = ee_position(app)
    # 10 cm forward (WebXR -z) and 5 cm up (WebXR +y)
    phone.stream("arm", 1.2, lambda f: (0.0, 0.05 * min(1.0, 1.5 * f), -0.10 * min(1.0, 1.5 * f)))
    settle()
    moved = ee_position(app) - before
    np.testing.assert_allclose(moved, [0.10, 0.0, 0.05], atol=0.02)


def test_a_gripper_swipe_closes_the_gripper(app: TeleopApp, phone: Phone) -> None:
    phone.stream("arm", 0.8, lambda _: (0.0, 0.0, 0.0), gripper_at=lambda f: min(1.0, 2.0 * f))
    settle(0.8)
    assert app.session.targets().gripper == 1.0
    assert float(app.session.observation[ObsKey.GRIPPER_OPENING]) > 0.5
    phone.stream("arm", 0.5, lambda _: (0.0, 0.0, 0.0), gripper_at=lambda _: -1.0)
    assert app.session.targets().gripper == 0.0


def test_base_mode_moves_and_turns_the_base(app: TeleopApp, phone: Phone) -> None:
    before = base_pose(app)

    def turned(fraction: float) -> dict:
        w, x, y, z = quat_from_axis_angle([0, 1, 0], 0.3 * min(1.0, 2.0 * fraction))  # WebXR up: turn left
        return {"x": x, "y": y, "z": z, "w": w}

    phone.stream("base", 1.5, lambda f: (0.0, 0.0, -0.15 * min(1.0, 2.0 * f)), quat_at=turned)
    settle(1.0)
    moved = base_pose(app) - before
    assert moved[0] > 0.1 and abs(moved[1]) < 0.05
    assert moved[2] == pytest.approx(0.3, abs=0.08)


def test_a_second_device_cannot_drive_the_arm(app: TeleopApp, phone: Phone) -> None:
    second = Phone(app.urls()[0], "phone-b")
    try:
        stop = threading.Event()
        holder = threading.Thread(target=lambda: phone.stream("arm", 1.6, lambda _: (0.0, 0.0, 0.0)))
        holder.start()
        time.sleep(0.3)
        ee_target = app.session.targets().ee_target_world
        base_before = base_pose(app)
        second.stream("arm", 1.0, lambda f: (0.0, 0.0, -0.1 * f))  # asks for the arm, gets the base
        holder.join()
        stop.set()
        settle()
        np.testing.assert_allclose(app.session.targets().ee_target_world, ee_target, atol=1e-9)
        assert base_pose(app)[0] - base_before[0] > 0.04
    finally:
        second.close()


def test_stale_and_malformed_messages_do_not_move_the_robot(app: TeleopApp, phone: Phone) -> None:
    counts = app.session.counts
    stale_before, malformed_before = counts.stale, counts.malformed
    phone.stream("arm", 0.3, lambda _: (0.0, 0.0, 0.0))
    settle(0.1)
    target = app.session.targets().ee_target_world
    old = time.time() * 1000 - 5000
    for i in range(5):
        phone.send(phone.pose("arm", (0.0, 0.0, -0.5), timestamp=old + i))  # older than the last accepted
    for bad in (
        {"timestamp": time.time() * 1000, "device_id": "phone-a", "teleop_mode": "arm", "position": {"x": 0}},
        {"timestamp": "now", "device_id": "phone-a"},
        ["not", "an", "object"],
        {"timestamp": time.time() * 1000, "state_update": "explode"},
    ):
        phone.send(bad)
    wait_until(lambda: counts.stale >= stale_before + 5 and counts.malformed >= malformed_before + 4)
    settle(0.3)
    np.testing.assert_allclose(app.session.targets().ee_target_world, target, atol=1e-12)
    phone.idle()


def test_silence_holds_the_robot(app: TeleopApp, phone: Phone) -> None:
    silences = app.session.counts.silences
    start = time.monotonic()
    while time.monotonic() - start < 0.5:  # moving, then the messages stop with the finger down
        phone.send(phone.pose("arm", (0.0, 0.0, -0.2 * (time.monotonic() - start))))
        time.sleep(1.0 / RATE_HZ)
    settle(0.4)  # > 250 ms of silence
    assert app.session.counts.silences == silences + 1
    assert not app.session.targets().enabled
    held = app.session.targets().ee_target_world
    phone.send(phone.pose("arm", (0.0, 0.0, -1.0)))  # resuming is a new touch: its first messages are skipped
    settle(0.5)
    np.testing.assert_allclose(app.session.targets().ee_target_world, held, atol=1e-12)


def test_an_episode_between_start_and_end_is_recorded(app: TeleopApp, phone: Phone) -> None:
    out = Path(app.config.out)
    recorded = app.session.counts.episodes_recorded
    steps_before = app.session.counts.recorded_steps
    phone.state("episode_started")
    phone.stream("arm", 1.0, lambda f: (0.05 * f, 0.0, 0.0))
    assert phone.statuses[-1]["recording"] is True  # the page shows it
    phone.state("episode_ended")
    wait_until(lambda: app.session.counts.episodes_recorded == recorded + 1)
    dataset = open_dataset(out)
    assert len(dataset) == recorded + 1
    episode = dataset.episode(len(dataset) - 1)
    steps = app.session.counts.recorded_steps - steps_before
    assert episode.num_steps == steps and 3 <= steps <= 14  # 1 s at 10 Hz, fewer when the machine is loaded
    assert episode.attrs["source"] == "teleop" and episode.attrs["annotated"] is False
    assert episode.attrs["control"] == "whole_body" and episode.attrs["prompt"] == "green cube"
    assert episode.task == "cube" and episode.seed == app.session.seed
    assert set(np.asarray(episode["action/mode"][:]).tolist()) == {1}  # dense
    assert set(np.asarray(episode["action/segment"][:]).tolist()) == {0}
    assert episode.attrs["num_keyposes"] == 0


def test_reset_env_discards_an_unfinished_episode_and_resets_the_scene(app: TeleopApp, phone: Phone) -> None:
    counts = app.session.counts
    recorded, discarded, seed = counts.episodes_recorded, counts.episodes_discarded, app.session.seed
    phone.state("episode_started")
    phone.stream("arm", 0.5, lambda f: (0.0, 0.0, -0.05 * f))
    phone.state("reset_env")
    wait_until(lambda: app.session.seed == seed + 1)
    settle(0.3)
    assert counts.episodes_discarded == discarded + 1 and counts.episodes_recorded == recorded
    assert len(open_dataset(app.config.out)) == recorded
    np.testing.assert_allclose(base_pose(app), [0.0, 0.0, 0.0], atol=0.01)
    assert not list((Path(app.config.out) / "episodes").glob(".incomplete-*"))


def test_the_robot_target_stays_in_the_world_while_the_base_turns(app: TeleopApp) -> None:
    targets = app.session.targets()
    in_base = app.session.mapping.ee_target_base(np.array([0.0, 0.0, math.pi]))
    np.testing.assert_allclose(in_base[:2], -targets.ee_target_world[:2], atol=1e-9)
