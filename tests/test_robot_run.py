"""``homer run --robot tidybot``: the laptop's control loop against a fake WBC servicer on a real gRPC
server, recorded cameras of a simulated scene, and the tiny policies (in-process, or behind a real
policy server)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import numpy as np
import pytest
from homer.clients.robot.camera_specs import parse_camera_specs
from homer.clients.robot.loop import LateChunkTrimmer, RobotLoop
from homer.clients.robot.observe import SIM_CROP_BOX, ObserveConfig, RobotKinematics, RobotObserver, StaleFrameError
from homer.clients.robot.run import parse_config, run, stop_on_signals
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.services.server import build_server
from homer.services.wbc.server import SERVICE_NAME
from homer_client import wire
from homer_client.v1 import wbc_pb2, wbc_pb2_grpc
from homer_client.vocabulary import PolicyMode
from homer_client.wbc import RobotState, WbcClient

from homer_policy.agent import AgentConfig, HybridAgent
from homer_policy.data.store import open_dataset
from homer_robot.cameras.base import CameraFrame
from homer_robot.cameras.recorded import RecordedCamera, write_frame_folder
from homer_robot.frames import wrap_to_pi
from homer_wbc.robot_model import ARM_RETRACT_Q, SIM_ARM_MOUNT

CAMERAS = ("base1", "base2", "wrist")


class FakeWbc(wbc_pb2_grpc.WholeBodyControllerServicer):
    """A robot that never moves: records StartEpisode, Track, Stop and Measure, answers the retract posture."""

    def __init__(self) -> None:
        self.starts: list[str] = []
        self.targets: list[np.ndarray] = []
        self.grippers: list[float] = []
        self.stops: list[str] = []
        self.measures = 0
        self.episode: str | None = None

    def _state(self) -> wbc_pb2.RobotState:
        gripper = self.grippers[-1] if self.grippers else 0.0
        return wbc_pb2.RobotState(
            base_pose_odom=[0.0, 0.0, 0.0], arm_q=wrap_to_pi(ARM_RETRACT_Q).tolist(), gripper=gripper
        )

    def GetInfo(self, request, context):
        return wbc_pb2.RobotInfo(dt=0.1, ee_site="pinch_site")

    def StartEpisode(self, request, context):
        self.starts.append(request.episode_id)
        self.episode = request.episode_id
        return wbc_pb2.StartEpisodeResponse(measured=self._state())

    def Track(self, request, context):
        if request.episode_id != self.episode:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "no episode")
        position, quaternion = wire.pose_from_proto(request.target, "target", normalize=False)
        self.targets.append(np.concatenate([position, quaternion]))
        self.grippers.append(request.gripper)
        return wbc_pb2.TrackResponse(measured=self._state(), converged=True)

    def Stop(self, request, context):
        self.stops.append(request.reason)
        self.episode = None
        return wbc_pb2.StopResponse(measured=self._state())

    def Measure(self, request, context):
        self.measures += 1
        return wbc_pb2.MeasureResponse(measured=self._state())


@pytest.fixture
def fake_wbc():
    servicer = FakeWbc()
    running = build_server([(wbc_pb2_grpc.add_WholeBodyControllerServicer_to_server, servicer)], [SERVICE_NAME])
    yield servicer, running.address
    running.server.stop(grace=None)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, dict]:
    """Folders of 40 copies of each camera's frame of a simulated cube scene (``recorded:PATH``), and its observation."""
    env = HomerEnv("cube", EnvConfig(image_size=(96, 96)))
    try:
        obs = env.reset(0)
        base_from_world = np.linalg.inv(env.world_from_base())
    finally:
        env.close()
    root = tmp_path_factory.mktemp("frames")
    for cam in CAMERAS:
        base_from_camera = None if cam == "wrist" else base_from_world @ obs["world_from_camera"][cam]
        depth = None if cam == "wrist" else obs["depth"][cam]
        frames = [
            CameraFrame(cam, obs["rgb"][cam], depth, obs["intrinsics"][cam], 0.1 * i, i, base_from_camera)
            for i in range(40)
        ]
        write_frame_folder(root / cam, frames)
    return root, obs


@pytest.fixture(scope="module")
def scene_frames(scene) -> Path:
    return scene[0]


def cameras_of(root: Path) -> dict[str, RecordedCamera]:
    return {cam: RecordedCamera.from_folder(root / cam) for cam in CAMERAS}


@dataclass
class Chunk:
    actions: np.ndarray
    modes: np.ndarray


class SlowDense:
    """A dense predictor answering after ``delay_s``: 8 actions, action i moves +x by (i + 1) mm."""

    def __init__(self, delay_s: float) -> None:
        self.delay_s = delay_s
        self.calls = 0

    def predict(self, images, proprio) -> Chunk:
        self.calls += 1
        time.sleep(self.delay_s)
        actions = np.zeros((8, 7))
        actions[:, 0] = 0.001 * np.arange(1, 9)
        return Chunk(actions, np.full(8, PolicyMode.DENSE.label))


def dense_loop(address: str, root: Path, dense, cameras=None) -> tuple[RobotLoop, LateChunkTrimmer, WbcClient]:
    client = WbcClient(address, timeout_s=1.0)
    observer = RobotObserver(cameras or cameras_of(root), ObserveConfig(image_hw=(48, 48), num_points=64))
    trimmer = LateChunkTrimmer(dense, 0.1, 8)
    agent = HybridAgent(None, trimmer, AgentConfig(start_mode="dense", cameras=CAMERAS, gripper_threshold=None))
    return RobotLoop(client, observer, agent, 10.0, trimmer), trimmer, client


def test_camera_specs_name_each_camera_with_its_kind_and_argument() -> None:
    specs = parse_camera_specs("base1=realsense:123,wrist=rtsp:rtsp://10.0.0.2/color, base2=recorded:/tmp/b")
    assert [(s.name, s.kind, s.argument) for s in specs] == [
        ("base1", "realsense", "123"),
        ("wrist", "rtsp", "rtsp://10.0.0.2/color"),
        ("base2", "recorded", "/tmp/b"),
    ]
    for bad in ("base1=webcam:0", "base1", "", "a=rtsp:x,a=rtsp:y"):
        with pytest.raises(ValueError):
            parse_camera_specs(bad)


def test_the_observation_of_the_simulated_scene_matches_the_simulator_with_its_crop(scene) -> None:
    root, sim_obs = scene
    config = ObserveConfig(image_hw=(96, 96), num_points=1024, crop_box_arm_mount=SIM_CROP_BOX)
    observer = RobotObserver(cameras_of(root), config, RobotKinematics(SIM_ARM_MOUNT))  # the simulator's robot
    measured = RobotState(sim_obs["base_pose"], wrap_to_pi(sim_obs["q"][3:]), sim_obs["gripper_opening"])
    observer.start_episode(RobotState(np.zeros(3), measured.arm_q, 0.0))
    timed = observer.observe(measured, 0)
    obs = timed.obs
    np.testing.assert_allclose(obs["ee_pose_world"], sim_obs["ee_pose_world"], atol=1e-6)
    np.testing.assert_allclose(obs["ee_pose_base"], sim_obs["ee_pose_base"], atol=1e-6)
    np.testing.assert_allclose(obs["q"], sim_obs["q"], atol=1e-9)
    np.testing.assert_allclose(obs["point_cloud"], sim_obs["point_cloud"], atol=1e-4)
    for cam in CAMERAS:
        np.testing.assert_allclose(obs["world_from_camera"][cam], sim_obs["world_from_camera"][cam], atol=1e-6)
        assert obs["rgb"][cam].shape == (96, 96, 3)
    assert set(timed.frame_ages_s) == set(CAMERAS) and timed.timestamp_s > 0


def test_the_robots_crop_keeps_only_its_table_box_so_a_floor_scene_is_empty(scene) -> None:
    observer = RobotObserver(cameras_of(scene[0]), ObserveConfig(image_hw=(96, 96), num_points=64))
    obs = observer.observe(RobotState(np.zeros(3), wrap_to_pi(ARM_RETRACT_Q), 0.0), 0).obs
    assert not np.any(obs["point_cloud"])  # HoMeR's box starts 4.5 cm above the floor: zeros, as the simulator


def test_a_late_dense_chunk_loses_the_actions_of_the_periods_already_past(fake_wbc, scene_frames) -> None:
    servicer, address = fake_wbc
    loop, trimmer, client = dense_loop(address, scene_frames, SlowDense(0.25))
    try:
        report = loop.run("late", max_steps=6, reset=False)
    finally:
        client.close()
    assert report.ended == "max_steps" and report.steps == 6 and report.error == ""
    assert trimmer.drops and trimmer.drops[0] >= 2  # 0.25 s: at least two periods late
    assert report.late_chunks == len(trimmer.drops) and report.trimmed_actions == sum(trimmer.drops)
    # The robot does not move, so the first target is the start pose plus the first action kept.
    first_dx = servicer.targets[0][0] - loop.observer.kinematics.ee_pose_world()[0]
    assert first_dx == pytest.approx(0.001 * (1 + trimmer.drops[0]), abs=1e-9)
    assert report.missed_periods >= 2  # the late answer's periods passed without a Track
    assert servicer.stops and "max_steps" in servicer.stops[-1]


def test_a_stale_frame_holds_the_robot_and_ends_the_episode_with_the_reason(fake_wbc, scene_frames) -> None:
    servicer, address = fake_wbc

    class AgingCamera:
        """Fresh frames for three reads, then the same frame, a second old."""

        def __init__(self, inner: RecordedCamera) -> None:
            self.inner, self.name, self.reads = inner, inner.name, 0

        def read(self, timeout_s: float = 1.0) -> CameraFrame:
            self.reads += 1
            frame = self.inner.read(timeout_s)
            if self.reads > 3 and self.name == "base2":
                return CameraFrame(**{**frame.__dict__, "timestamp_s": time.monotonic() - 1.0})
            return frame

        def close(self) -> None:
            pass

    cameras = {name: AgingCamera(camera) for name, camera in cameras_of(scene_frames).items()}
    loop, _, client = dense_loop(address, scene_frames, SlowDense(0.0), cameras)
    try:
        report = loop.run("stale", max_steps=20, reset=False)
    finally:
        client.close()
    assert report.ended == "error" and StaleFrameError.__name__ in report.error
    assert "base2" in report.error and "stale camera frame" in report.error
    assert report.steps == 3 and len(servicer.targets) == 3
    assert servicer.measures == 3  # a fresh state for every observation after StartEpisode's (the 4th went stale)
    assert report.held and len(servicer.stops) == 1 and "error" in servicer.stops[0]


@pytest.mark.parametrize(("sent", "named"), [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_an_operator_interrupt_stops_the_robot_and_ends_the_episode(fake_wbc, scene_frames, sent, named) -> None:
    servicer, address = fake_wbc
    loop, _, client = dense_loop(address, scene_frames, SlowDense(0.0))
    before = signal.getsignal(sent)
    timer = threading.Timer(0.45, lambda: os.kill(os.getpid(), sent))
    try:
        with stop_on_signals(loop):
            timer.start()
            report = loop.run("interrupted", max_steps=30, reset=False)
    finally:
        timer.cancel()
        client.close()
    assert report.ended == "stopped" and report.held
    assert 1 <= report.steps < 30 and len(servicer.targets) == report.steps
    assert len(servicer.stops) == 1 and "stopped" in servicer.stops[0]
    assert named in loop.stop_reason
    assert signal.getsignal(sent) is before  # the handlers are put back


@pytest.mark.slow
def test_homer_run_drives_the_tiny_policies_through_the_services_and_records_the_episode(
    fake_wbc, scene_frames, tmp_path
) -> None:
    from homer.services.launcher import launch_services

    from tests.tiny_policies import save_tiny_policies

    servicer, address = fake_wbc
    policies = save_tiny_policies(tmp_path / "run")
    specs = ",".join(f"{cam}=recorded:{scene_frames / cam}" for cam in CAMERAS)
    with launch_services(["--policy", str(policies), "--threads", "1"]) as services:
        config = parse_config(
            ["--robot", "tidybot", "--task", "cube", "--prompt", "red cube", "--cameras", specs]
            + ["--wbc", address, "--policy-server", services.address("policy")]
            + ["--keypoints", services.address("keypoints"), "--max-steps", "8", "--out", str(tmp_path / "data")]
        )
        report = run(config)
    assert report.error == "" and report.ended in ("max_steps", "terminated")
    assert len(servicer.starts) == 1 and report.steps == len(servicer.targets) >= 1
    assert report.held and len(servicer.stops) == 1
    episode = open_dataset(tmp_path / "data").episode(0)
    assert episode.num_steps == report.steps
    np.testing.assert_allclose(episode["action/ee_target_world"][:], np.stack(servicer.targets), atol=1e-12)
    np.testing.assert_allclose(episode["action/gripper"][:], servicer.grippers)
    assert episode["action/mode"][0] == PolicyMode.KEYPOSE.label  # the tiny keypose policy decides first
    assert episode.attrs["ended"] == report.ended and episode.attrs["episode_id"] == report.episode_id
    observed_at_s = np.asarray(episode.attrs["observed_at_s"])
    assert len(observed_at_s) == report.steps and np.all(np.diff(observed_at_s) > 0)  # time-stamped, in order
    keyposes = episode.keyposes()
    assert len(keyposes["start_step"]) >= 1 and keyposes["start_step"][0] == 0  # the first decision's segment


@pytest.mark.slow
def test_homer_run_refuses_a_base_arm_policy_server_before_the_robot_moves(fake_wbc, scene_frames, tmp_path) -> None:
    from homer.services.launcher import launch_services

    from tests.tiny_policies import save_tiny_policies

    servicer, address = fake_wbc
    policies = save_tiny_policies(tmp_path / "run", control="base_arm")
    specs = ",".join(f"{cam}=recorded:{scene_frames / cam}" for cam in CAMERAS)
    with launch_services(["--policy", str(policies), "--threads", "1"]) as services:
        config = parse_config(
            ["--robot", "tidybot", "--task", "cube", "--prompt", "red cube", "--cameras", specs]
            + ["--wbc", address, "--policy-server", services.address("policy")]
            + ["--keypoints", services.address("keypoints")]
        )
        with pytest.raises(ValueError, match="serves base_arm .*B\\+A.* homer run drives whole-body"):
            run(config)
    assert servicer.starts == [] and servicer.targets == []  # no episode started, nothing tracked


def test_homer_run_refuses_a_bad_camera_spec_with_exit_status_2(capsys) -> None:
    from homer.cli import main

    assert main(["run", "--robot", "tidybot", "--task", "cube", "--cameras", "base1=webcam:0"]) == 2
    assert "expected NAME=KIND:ARG" in capsys.readouterr().err
