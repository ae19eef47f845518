"""Reliability of the services and the remote evaluation: concurrency, crashes, bad input.

Real servers throughout (``homer <part> serve`` subprocesses, or in-process ``build_server``
for the session-recovery details), real MuJoCo episodes, tiny random checkpoints
(``homer_policy.tiny``). Every test has a time bound (``pytest.mark.timeout``); a server is
killed with SIGKILL *between* two calls of the episode (``kill_at_call``), deterministically.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager

os.environ.setdefault("MUJOCO_GL", "egl")

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig, parse_config
from homer.clients.evaluation.results import EpisodeResult, EvalSummary
from homer.clients.remote import RemoteController, RemoteStack
from homer.services.launcher import ServiceFailed, ServiceProcess, launch_services, service_process
from homer_client import wire
from homer_client.channel import ServiceError, open_channel
from homer_client.keypoints import KeypointClient
from homer_client.policy import DenseChunk, KeyposeAction, PolicyClient
from homer_client.v1 import common_pb2, keypoint_pb2, policy_pb2, wbc_pb2
from homer_client.wbc import WbcClient

from homer import cli
from homer_policy.tiny import save_tiny_policies

TOKEN = "reliability-token"
TASK = "cube"
SEED = 100000
METHODS = {
    "wbc": "/homer.v1.WholeBodyController/Solve",
    "keypoints": "/homer.v1.KeypointService/Locate",
    "policy": "/homer.v1.PolicyService/Act",
}
SERVICE_LABELS = {"wbc": "WBC", "keypoints": "keypoint", "policy": "policy"}
# Raw request payloads that are not a valid protobuf message: a varint that never ends, a field
# number 0, and a length-delimited field longer than the payload.
GARBAGE: tuple[bytes, ...] = (b"\xff" * 12, b"\x00\x01\x02garbage", b"\x12\xff\x01abc")
SHORT_DEADLINE_S = 3.0  # retry deadline of the "server stays down" tests
SLACK_S = 3.0  # a busy 2-core machine: scheduling, the episode's own step, the failing attempt


# --------------------------------------------------------------------------- fixtures and helpers


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory):
    return save_tiny_policies(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="module")
def services(run_dir):
    """WBC, keypoint (color) and policy servers shared by the tests that do not kill them."""
    with launch_services(["--policy", str(run_dir)], token=TOKEN) as running:
        yield running


@pytest.fixture(scope="module")
def addresses(services) -> dict[str, str]:
    return {name: services.address(name) for name in ("wbc", "keypoints", "policy")}


@pytest.fixture(scope="module")
def scene_obs() -> dict:
    """One observation of a real scene (3 cameras of 128x128 RGB-D, a 1024-point cloud)."""
    from homer.clients.sim.env import HomerEnv

    with HomerEnv(TASK) as env:
        obs = env.reset(SEED)
        obs["prompt"] = env.task.prompt()
    return obs


def eval_args(run_dir, *argv: str) -> EvalConfig:
    """``homer eval`` flags: in-process on ``run_dir``'s checkpoints, or with ``--remote`` on the servers' alone."""
    checkpoints = [] if "--remote" in argv else ["--policy", str(run_dir)]
    return parse_config(["--task", TASK, *checkpoints, *argv])


def remote_flags(addresses: dict[str, str], **override: str) -> list[str]:
    chosen = addresses | override
    return [
        "--remote",
        "--token",
        TOKEN,
        "--wbc",
        chosen["wbc"],
        "--policy-server",
        chosen["policy"],
        "--keypoints",
        chosen["keypoints"],
    ]


def episode_key(result: EpisodeResult) -> tuple:
    return (
        result.seed,
        result.steps,
        result.success,
        result.terminated_by_policy,
        result.decisions,
        result.salient_points,
        result.final_ee_pose_world,
        result.error,
    )


def run_remote(config: EvalConfig) -> tuple[EvalSummary, RemoteStack]:
    """``evaluate`` through a stack the test can inspect afterwards (closed already)."""
    stack = RemoteStack.connect(config.remote)
    try:
        return evaluate(config, remote=stack)[0], stack
    finally:
        stack.close()


class Restartable(AbstractContextManager):
    """``homer <name> serve`` on a fixed port, which a test may SIGKILL and start again."""

    def __init__(self, name: str, arguments: list[str], port: int) -> None:
        self.name, self.arguments, self.port = name, arguments, port
        self.address = f"127.0.0.1:{port}"
        self._running: list[tuple[AbstractContextManager, ServiceProcess]] = []
        self._killed: set[int] = set()

    def start(self) -> None:
        """Start it and wait until it is healthy (the launcher's health wait)."""
        context = service_process(self.name, self.arguments, token=TOKEN, port=self.port)
        self._running.append((context, context.__enter__()))

    def start_in_background(self) -> threading.Thread:
        thread = threading.Thread(target=self.start, daemon=True)
        thread.start()
        return thread

    def kill(self) -> None:
        process = self._running[-1][1].process
        process.kill()
        process.wait()
        self._killed.add(process.pid)

    def __exit__(self, *exc_info: object) -> None:
        for context, service in reversed(self._running):
            try:
                context.__exit__(None, None, None)
            except ServiceFailed:
                if service.process.pid not in self._killed:  # only a process we killed may exit with -9
                    raise


def kill_at_call(monkeypatch: pytest.MonkeyPatch, owner: type, method: str, n: int, action: Callable[[], None]) -> dict:
    """Run ``action`` (kill, restart ...) just before the ``n``-th call of ``owner.method``; the
    returned dict gets ``killed_at`` (monotonic s), ``call_s`` (that call's duration),
    ``slowest_s`` (the longest call from the ``n``-th on) and ``failed_at`` (when a call of the
    method raised ``ServiceError`` first)."""
    original = getattr(owner, method)
    calls = itertools.count(1)
    record: dict = {}

    def wrapper(self, *args, **kwargs):
        number = next(calls)
        if number == n:
            action()
            record["killed_at"] = time.monotonic()
        started = time.monotonic()
        try:
            return original(self, *args, **kwargs)
        except ServiceError:
            record.setdefault("failed_at", time.monotonic())
            raise
        finally:
            if number == n:
                record["call_s"] = time.monotonic() - started
            if number >= n:
                record["slowest_s"] = max(record.get("slowest_s", 0.0), time.monotonic() - started)

    monkeypatch.setattr(owner, method, wrapper)
    return record


def assert_serving(name: str, address: str, scene_obs: dict) -> None:
    """The server answers health SERVING and a good request of its main method."""
    channel = open_channel(address)
    try:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING, name
    finally:
        channel.close()
    if name == "wbc":
        with WbcClient(address, token=TOKEN) as wbc:
            ee = scene_obs["ee_pose_world"]
            assert wbc.solve(scene_obs["q"], ee[:3] + [0.05, 0.0, 0.0], ee[3:]).q_command.shape == (10,)
    elif name == "keypoints":
        with KeypointClient(address, token=TOKEN) as keypoints:
            result = keypoints.locate(scene_obs["prompt"], _frames(scene_obs), backend="color")
            assert result.points and result.points[0].point_world is not None
    else:
        with PolicyClient(address, token=TOKEN) as policy:
            policy.reset(seed=0)
            assert isinstance(policy.act_keypose(scene_obs), KeyposeAction)
            assert isinstance(policy.act_dense(scene_obs), DenseChunk)


def _frames(obs: dict, cameras: tuple[str, ...] = ("base1", "base2", "wrist")) -> list[dict]:
    return [
        {
            "name": cam,
            "rgb": obs["rgb"][cam],
            "depth": obs["depth"][cam],
            "intrinsics": obs["intrinsics"][cam],
            "world_from_camera": obs["world_from_camera"][cam],
        }
        for cam in cameras
    ]


# --------------------------------------------------------------------------- bad input


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", ["wbc", "keypoints", "policy"])
def test_garbage_bytes_get_a_clear_error_and_the_server_stays_up(name, services, addresses, scene_obs) -> None:
    channel = open_channel(addresses[name], token=TOKEN)
    try:
        raw = channel.unary_unary(METHODS[name], request_serializer=None, response_deserializer=None)
        for payload in GARBAGE:
            with pytest.raises(grpc.RpcError) as info:
                raw(payload, timeout=10)
            code, details = info.value.code(), info.value.details()
            assert code == grpc.StatusCode.INVALID_ARGUMENT, (payload, code, details)
            assert f"request to {METHODS[name]} is not a valid serialized" in details, details
            assert details, f"{name}: no message for {payload!r}"
            assert services.processes[name].alive()
            assert_serving(name, addresses[name], scene_obs)
    finally:
        channel.close()


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", ["wbc", "keypoints", "policy"])
def test_wrong_token_is_unauthenticated_and_names_the_service(name, services, addresses, scene_obs) -> None:
    clients = {"wbc": WbcClient, "keypoints": KeypointClient, "policy": PolicyClient}
    for token in ("wrong-token", None):
        with clients[name](addresses[name], token=token, retry_deadline_s=0.0) as client:
            with pytest.raises(ServiceError) as info:
                if name == "wbc":
                    client.info()
                elif name == "keypoints":
                    client.locate(scene_obs["prompt"], _frames(scene_obs))
                else:
                    client.reset(seed=0)
        assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert ("wrong token" if token else "missing") in info.value.details()
        assert f"{SERVICE_LABELS[name]} service at {addresses[name]}" in str(info.value)
        assert services.processes[name].alive()
        assert_serving(name, addresses[name], scene_obs)


def _wrong_shape_requests(name: str, scene_obs: dict, session_id: str) -> list[tuple[object, str]]:
    """(request, a word the INVALID_ARGUMENT message must contain), built past the clients' checks."""
    ee = scene_obs["ee_pose_world"]
    if name == "wbc":
        target = common_pb2.Pose(position=list(ee[:3]), quaternion=list(ee[3:]))
        return [
            (wbc_pb2.SolveRequest(q=list(scene_obs["q"][:5]), target=target), "expected 10 joint positions"),
            (
                wbc_pb2.SolveRequest(
                    q=list(scene_obs["q"]), target=common_pb2.Pose(position=[0.5, 0.0], quaternion=[1, 0, 0, 0])
                ),
                "target.position",
            ),
        ]
    if name == "keypoints":

        def calibrated_frame() -> common_pb2.CameraFrame:
            return wire.camera_frame_from_arrays(
                "base1",
                scene_obs["rgb"]["base1"],
                None,
                scene_obs["intrinsics"]["base1"],
                scene_obs["world_from_camera"]["base1"],
                image_format="raw",
            )

        frame = calibrated_frame()
        frame.depth.CopyFrom(wire.numpy_to_tensor(np.ones((64, 64), np.float32)))  # not the image's 128 x 128
        truncated = calibrated_frame()
        truncated.depth.CopyFrom(common_pb2.Tensor(dtype="float32", shape=[128, 128], data=b"\0" * 100))
        return [
            (keypoint_pb2.LocateRequest(prompt="cube", frames=[frame], backend="color"), "depth"),
            (keypoint_pb2.LocateRequest(prompt="cube", frames=[truncated], backend="color"), "needs 65536 bytes"),
        ]
    proprio = policy_pb2.Proprioception(
        ee_pose_world=common_pb2.Pose(position=list(ee[:3]), quaternion=list(ee[3:])), gripper_opening=0.0
    )
    five_columns = policy_pb2.Observation(
        proprio=proprio, point_cloud=wire.numpy_to_tensor(np.zeros((100, 5), np.float32))
    )
    small_frames = policy_pb2.Observation(proprio=proprio)
    small_frames.frames.add(name="base1", rgb=wire.numpy_to_image(np.zeros((32, 32, 3), np.uint8), "raw"))
    small_frames.frames.add(name="wrist", rgb=wire.numpy_to_image(np.zeros((16, 16, 3), np.uint8), "raw"))
    return [
        (
            policy_pb2.ActRequest(session_id=session_id, observation=five_columns, policy_mode=policy_pb2.MODE_KEYPOSE),
            "N x 6",
        ),
        (
            policy_pb2.ActRequest(session_id=session_id, observation=small_frames, policy_mode=policy_pb2.MODE_DENSE),
            "same height x width",
        ),
    ]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("name", ["wbc", "keypoints", "policy"])
def test_wrong_shapes_are_invalid_argument_and_the_server_stays_up(name, services, addresses, scene_obs) -> None:
    session_id = ""
    if name == "policy":
        with PolicyClient(addresses["policy"], token=TOKEN) as policy:
            session_id = policy.reset(seed=0)
    channel = open_channel(addresses[name], token=TOKEN)
    try:
        for request, word in _wrong_shape_requests(name, scene_obs, session_id):
            call = channel.unary_unary(
                METHODS[name], request_serializer=type(request).SerializeToString, response_deserializer=None
            )
            with pytest.raises(grpc.RpcError) as info:
                call(request, timeout=10)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
            assert word in info.value.details(), (word, info.value.details())
            assert services.processes[name].alive()
            assert_serving(name, addresses[name], scene_obs)
    finally:
        channel.close()


# --------------------------------------------------------------------------- concurrency


@pytest.fixture(scope="module")
def one_at_a_time_policy(run_dir) -> Iterator[str]:
    """A policy server that runs each Act alone (``--max-batch 1``), so that every answer is the
    one-request forward pass, whatever other sessions ask at the same time."""
    with service_process("policy", ["--policy", str(run_dir), "--max-batch", "1"], token=TOKEN) as service:
        yield service.address


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_eight_concurrent_evaluations_equal_eight_separate_runs(run_dir, addresses, one_at_a_time_policy) -> None:
    """Eight threads, each its own environment, clients and policy session, against one set of
    servers. Half run the hybrid agent from keypose mode (Locate + keypose Act, then dense
    chunks), half start in dense mode (several dense chunks, each drawn from the session's noise
    stream after the previous one, so sessions sharing or reseeding one stream would show).

    The policy server runs one request at a time: a batched forward pass rounds differently
    from a lone one (by ~1e-7, depending on the CPU), and 48 closed-loop steps carry that into
    the final pose, so episodes that shared batches could not equal the separate runs bit for
    bit. What batching may change and what it must not is tested in tests/test_policy_batching.py."""
    seeds = [SEED + i for i in range(8)]
    max_steps = 48

    def one(seed: int) -> EpisodeResult:
        extra = ["--dense-only"] if seed % 2 else []
        args = eval_args(
            run_dir,
            "--seed-start",
            str(seed),
            "--episodes",
            "1",
            "--max-steps",
            str(max_steps),
            *extra,
            *remote_flags(addresses, policy=one_at_a_time_policy),
        )
        return evaluate(args)[0].results[0]

    separate = [one(seed) for seed in seeds]
    with ThreadPoolExecutor(max_workers=8) as pool:
        concurrent = list(pool.map(one, seeds))
    for alone, together in zip(separate, concurrent):
        assert not alone.error and alone.steps == max_steps and alone.decisions >= 3, alone
        assert episode_key(together) == episode_key(alone)  # bit for bit
    assert len({tuple(r.final_ee_pose_world) for r in separate}) == 8  # eight different episodes


# --------------------------------------------------------------------------- a killed WBC server


@pytest.fixture
def baseline(run_dir, addresses) -> Callable[[int], EpisodeResult]:
    """The uninterrupted remote episode of ``SEED`` through the shared servers. (Not the in-process
    one: torch's float results depend on its thread count, which another test module may have
    changed in this process, while every server subprocess runs with the same default.)"""

    def run(max_steps: int) -> EpisodeResult:
        args = eval_args(
            run_dir,
            "--seed-start",
            str(SEED),
            "--episodes",
            "1",
            "--max-steps",
            str(max_steps),
            *remote_flags(addresses),
        )
        return evaluate(args)[0].results[0]

    return run


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killed_wbc_restarted_within_the_deadline_the_episode_continues(
    run_dir, addresses, free_port, baseline, monkeypatch
) -> None:
    expected = baseline(30)
    with Restartable("wbc", [], free_port) as wbc:
        wbc.start()
        restarts: list[threading.Thread] = []
        record = kill_at_call(
            monkeypatch, RemoteController, "solve", 10, lambda: (wbc.kill(), restarts.append(wbc.start_in_background()))
        )
        args = eval_args(
            run_dir,
            "--seed-start",
            str(SEED),
            "--episodes",
            "1",
            "--max-steps",
            "30",
            "--retry-deadline-s",
            "120",
            *remote_flags(addresses, wbc=wbc.address),
        )
        summary, _ = run_remote(args)
        restarts[0].join()
    result = summary.results[0]
    assert not result.error
    # A solve after the kill waited for the restarted server. (Not necessarily the first: that
    # step's solve may have been sent ahead and answered before the kill.)
    assert record["slowest_s"] > 0.3
    # the WBC is stateless: the interrupted episode is the uninterrupted one
    assert (result.steps, result.decisions, result.salient_points) == (
        expected.steps,
        expected.decisions,
        expected.salient_points,
    )
    assert result.final_ee_pose_world == pytest.approx(expected.final_ee_pose_world, abs=1e-9)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killed_wbc_not_restarted_ends_the_episode_with_a_clear_error(
    run_dir, addresses, free_port, monkeypatch, capsys
) -> None:
    with Restartable("wbc", [], free_port) as wbc:
        wbc.start()
        record = kill_at_call(monkeypatch, RemoteController, "solve", 10, wbc.kill)
        flags = [
            "--seed-start",
            str(SEED),
            "--max-steps",
            "30",
            "--retry-deadline-s",
            str(SHORT_DEADLINE_S),
            *remote_flags(addresses, wbc=wbc.address),
        ]
        # --keep-going: both episodes are recorded as failed with the error, and the run goes on
        summary, _ = run_remote(eval_args(run_dir, "--episodes", "2", "--keep-going", *flags))
        waited_s = record["failed_at"] - record["killed_at"]
        assert SHORT_DEADLINE_S - 0.1 <= waited_s <= SHORT_DEADLINE_S + SLACK_S, waited_s
        assert [r.success for r in summary.results] == [False, False]
        for result in summary.results:
            assert f"WBC service at {wbc.address} is unavailable" in result.error, result.error
            assert "Solve" in result.error
        # without --keep-going the command stops with exit code 1 and the message
        wbc.start()
        kill_at_call(monkeypatch, RemoteController, "solve", 10, wbc.kill)
        capsys.readouterr()
        started = time.monotonic()
        code = cli.main(["eval", "--task", TASK, "--episodes", "1", *flags])
        assert code == 1
        assert time.monotonic() - started < 60
        stderr = capsys.readouterr().err
        assert f"homer eval: WBC service at {wbc.address} is unavailable: Solve failed" in stderr, stderr[-2000:]


# --------------------------------------------------------------------------- a killed policy server


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killed_policy_server_restarted_the_session_is_reset_and_the_episode_continues(
    run_dir, addresses, free_port, baseline, monkeypatch
) -> None:
    expected = baseline(60)
    assert expected.decisions >= 2 and not expected.success  # a keypose, then dense chunks, up to the cap
    with Restartable("policy", ["--policy", str(run_dir)], free_port) as policy:
        policy.start()
        restarts: list[threading.Thread] = []
        record = kill_at_call(
            monkeypatch,
            PolicyClient,
            "act",
            2,  # the first dense decision
            lambda: (policy.kill(), restarts.append(policy.start_in_background())),
        )
        args = eval_args(
            run_dir,
            "--seed-start",
            str(SEED),
            "--episodes",
            "1",
            "--max-steps",
            "60",
            "--retry-deadline-s",
            "120",
            *remote_flags(addresses, policy=policy.address),
        )
        summary, stack = run_remote(args)
        restarts[0].join()
    result = summary.results[0]
    assert not result.error
    assert record["call_s"] > 0.3  # it waited for the restarted server
    assert stack.policy.session_restarts == 1
    # The session was lost just before its first dense draw, and the recreated session's noise
    # starts from the same seed, so here the episode equals the uninterrupted one. (Lost after a
    # dense draw, the remaining chunks would differ: see homer_client.policy.)
    assert (result.steps, result.decisions, result.salient_points) == (
        expected.steps,
        expected.decisions,
        expected.salient_points,
    )
    assert result.final_ee_pose_world == pytest.approx(expected.final_ee_pose_world, abs=1e-9)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killed_policy_server_not_restarted_ends_the_episode_with_a_clear_error(
    run_dir, addresses, free_port, monkeypatch, capsys
) -> None:
    with Restartable("policy", ["--policy", str(run_dir)], free_port) as policy:
        policy.start()
        record = kill_at_call(monkeypatch, PolicyClient, "act", 2, policy.kill)
        flags = [
            "--seed-start",
            str(SEED),
            "--max-steps",
            "60",
            "--retry-deadline-s",
            str(SHORT_DEADLINE_S),
            *remote_flags(addresses, policy=policy.address),
        ]
        summary, _ = run_remote(eval_args(run_dir, "--episodes", "1", "--keep-going", *flags))
        waited_s = record["failed_at"] - record["killed_at"]
        assert SHORT_DEADLINE_S - 0.1 <= waited_s <= SHORT_DEADLINE_S + SLACK_S, waited_s
        error = summary.results[0].error
        assert f"policy service at {policy.address} is unavailable: Act failed" in error, error
        policy.start()
        kill_at_call(monkeypatch, PolicyClient, "act", 2, policy.kill)
        capsys.readouterr()
        code = cli.main(["eval", "--task", TASK, "--episodes", "1", *flags])
        assert code == 1
        stderr = capsys.readouterr().err
        assert f"homer eval: policy service at {policy.address} is unavailable: Act failed" in stderr, stderr[-2000:]


# --------------------------------------------------------------------------- lost sessions, in detail


@pytest.fixture
def policy_server_on(run_dir) -> Callable[[int], object]:
    """``start(port)``: an in-process policy server on ``port`` (a fresh one has no sessions)."""
    from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server
    from homer.services.server import build_server

    from homer_policy.checkpoint import load_policy

    keypose, dense = load_policy(run_dir / "keypose"), load_policy(run_dir / "dense")
    started = []

    def start(port: int):
        running = build_server([add_to_server(PolicyServicer(keypose, dense))], [SERVICE_NAME], port=port)
        started.append(running)
        return running

    yield start
    for running in started:
        running.stop(grace=None)


@pytest.mark.timeout(120)
def test_a_lost_session_is_reset_with_its_seed_or_raised(policy_server_on, free_port, scene_obs) -> None:
    address = f"127.0.0.1:{free_port}"
    server = policy_server_on(free_port)
    with (
        PolicyClient(address, on_lost_session="reset", retry_deadline_s=20) as recovering,
        PolicyClient(address, on_lost_session="raise", retry_deadline_s=20) as strict,
    ):
        session = recovering.reset(prompt="cube", seed=7)
        strict.reset(seed=7)
        first_chunk = recovering.act_dense(scene_obs).actions
        assert isinstance(recovering.act_keypose(scene_obs), KeyposeAction)
        server.stop(grace=None)
        server = policy_server_on(free_port)  # a restarted server: no sessions
        # the failed Act is sent again as it was, in the mode it asked for
        chunk = recovering.act_dense(scene_obs)
        assert isinstance(chunk, DenseChunk)
        assert recovering.session_restarts == 1 and recovering.session_id == session
        # the noise restarted from the seed: the first chunk of a fresh session, same observation
        np.testing.assert_array_equal(chunk.actions, first_chunk)
        with pytest.raises(ServiceError) as info:
            strict.act_dense(scene_obs)
        assert info.value.code() == grpc.StatusCode.NOT_FOUND
        assert f"policy service at {address}: Act failed with NOT_FOUND" in str(info.value)
        assert strict.session_restarts == 0
        # a session id set by hand is never recreated behind the caller's back
        recovering.session_id = "set-by-hand"
        with pytest.raises(ServiceError, match="NOT_FOUND"):
            recovering.act_keypose(scene_obs)
    with pytest.raises(ValueError, match="on_lost_session"):
        PolicyClient(address, on_lost_session="ignore")
