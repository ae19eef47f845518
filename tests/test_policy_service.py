"""The policy gRPC server on a free port with tiny checkpoints saved through the project's
checkpoint code, talked to through real channels: health, reflection, GetInfo, keypose and
dense decisions equal to the in-process policies, session independence (interleaved and
8 concurrent clients; batching itself: tests/test_policy_batching.py; size and range limits:
tests/test_policy_limits.py), the mode contract (every Act names its mode; an old client's
string mode is refused, never misread), bad requests (and that the server keeps serving), the
token, the CLI, the remote HybridAgent, and a torch-free client import."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import threading

import grpc
import numpy as np
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from homer.services.policy.cli import BATCH_SIZES_PREFIX
from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server
from homer.services.server import build_server
from homer_client import wire
from homer_client.channel import open_channel, wait_for_health
from homer_client.policy import (
    DenseChunk,
    KeyposeAction,
    PolicyClient,
    RemoteDense,
    RemoteKeypose,
    observation_message,
)
from homer_client.v1 import common_pb2, policy_pb2, policy_pb2_grpc
from homer_client.vocabulary import ControlForm, PolicyMode, proprio_from_obs

from homer_policy.agent import AgentConfig, HybridAgent
from homer_policy.checkpoint import load_policy
from tests.policy_observations import clear_keypose_obs, make_obs
from tests.tiny_policies import CAMERAS, DENSE, KEYPOSE, SWITCH_STEP, save_keypose, save_tiny_policies

torch.set_num_threads(1)

REPO = pathlib.Path(__file__).resolve().parents[1]
TOKEN = "s3cret-policy"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> pathlib.Path:
    return save_tiny_policies(tmp_path_factory.mktemp("policy"))


@pytest.fixture(scope="module")
def local(checkpoints):
    """In-process policies loaded from the same checkpoints as the server's."""
    return load_policy(checkpoints / "keypose"), load_policy(checkpoints / "dense")


@pytest.fixture(scope="module")
def server(checkpoints):
    servicer = PolicyServicer(
        load_policy(checkpoints / "keypose"),
        load_policy(checkpoints / "dense"),
        str(checkpoints / "keypose"),
        str(checkpoints / "dense"),
    )
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0, token=TOKEN)
    running.servicer = servicer  # type: ignore[attr-defined]  # for the sessions' state
    yield running
    running.stop(grace=None)
    servicer.close()


@pytest.fixture
def client(server):
    with PolicyClient(server.address, token=TOKEN, retry_deadline_s=2.0) as policy:
        yield policy


def _images(obs: dict) -> np.ndarray:
    return np.stack([obs["rgb"][cam] for cam in CAMERAS])


def _assert_chunk_equals(remote: DenseChunk, expected_actions: np.ndarray, expected_modes: np.ndarray) -> None:
    steps = DENSE.execute_steps
    assert remote.actions.shape == (steps, 7) and remote.modes.shape == (steps,)
    np.testing.assert_array_equal(remote.actions[:, :3], expected_actions[:steps, :3])  # float64 on the wire
    np.testing.assert_allclose(
        remote.actions[:, 3:6], expected_actions[:steps, 3:6], rtol=0, atol=1e-12
    )  # via quaternion
    np.testing.assert_array_equal(remote.actions[:, 6], expected_actions[:steps, 6])
    np.testing.assert_array_equal(remote.modes, expected_modes[:steps])


def _code_and_details(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


# --------------------------------------------------------------------------- service basics


def test_health_reflection_and_info(server, client, checkpoints) -> None:
    with open_channel(server.address) as channel:  # health needs no token
        wait_for_health(channel, SERVICE_NAME, timeout_s=5.0)
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
    with open_channel(server.address, token=TOKEN) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        responses = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
        names = {service.name for response in responses for service in response.list_services_response.service}
        assert SERVICE_NAME in names
    info = client.info()
    assert info.keypose_checkpoint == str(checkpoints / "keypose") and info.dense_checkpoint == str(
        checkpoints / "dense"
    )
    assert (info.keypose_preset, info.dense_preset) == ("tiny", "tiny")
    assert info.conditioned and info.num_points == 64 and info.has_dense
    assert info.cameras == CAMERAS and info.image_hw == (36, 36) and info.chunk_execute_steps == 8
    assert info.control is ControlForm.WHOLE_BODY


def test_token_is_required(server) -> None:
    for token in (None, "wrong"):
        with PolicyClient(server.address, token=token, retry_deadline_s=0.5) as anonymous:
            code, details = _code_and_details(lambda: anonymous.reset(seed=1))
        assert code == grpc.StatusCode.UNAUTHENTICATED, details


# --------------------------------------------------------------------------- equality with in-process


def test_keypose_equals_in_process(client, local) -> None:
    keypose, _ = local
    client.reset(prompt="red cube", seed=3)
    for seed, salient in ((0, None), (1, np.array([0.45, 0.05, 0.35])), (2, None)):
        obs = make_obs(seed)
        remote = client.act_keypose(obs, salient_point=salient)
        expected = keypose.predict(obs["point_cloud"], proprio_from_obs(obs), salient)
        assert isinstance(remote, KeyposeAction) and remote.mode == "keypose"
        np.testing.assert_array_equal(remote.position, expected.position)
        np.testing.assert_array_equal(remote.quaternion, expected.quaternion)
        assert remote.gripper == expected.gripper
        assert remote.next_mode is PolicyMode.from_label(expected.next_mode) is PolicyMode.DENSE
        assert remote.inference_time_ms > 0
    # the conditioning point changes the answer (HoMeR-Cond)
    obs = make_obs(5)
    with_point = client.act_keypose(obs, salient_point=[0.3, -0.2, 0.2])
    assert not np.array_equal(with_point.position, client.act_keypose(obs).position)


def test_dense_equals_in_process_with_the_same_seed(client, local) -> None:
    _, dense = local
    obs_a, obs_b = make_obs(10), make_obs(11)
    client.reset(seed=42)
    first, second = client.act_dense(obs_a), client.act_dense(obs_b)
    dense.reseed(42)
    expected = [dense.predict(_images(obs), proprio_from_obs(obs)) for obs in (obs_a, obs_b)]
    for remote, local_chunk in zip((first, second), expected):
        _assert_chunk_equals(remote, local_chunk.actions, local_chunk.modes)
        assert remote.mode == "dense" and remote.inference_time_ms > 0
    # keypose after the first action (SWITCH_STEP = 0): chunk_plan hands over to it
    assert [PolicyMode.from_label(m) for m in first.modes] == ["dense"] * SWITCH_STEP + ["keypose"] + ["dense"] * (
        7 - SWITCH_STEP
    )
    assert first.next_mode is PolicyMode.KEYPOSE
    np.testing.assert_allclose(np.linalg.norm(first.delta_quaternions, axis=1), 1.0, atol=1e-12)
    # the same seed again reproduces the stream; another seed does not
    client.reset(seed=42)
    _assert_chunk_equals(client.act_dense(obs_a), expected[0].actions, expected[0].modes)
    client.reset(seed=43)
    assert not np.allclose(client.act_dense(obs_a).actions, first.actions)


def test_interleaved_sessions_equal_each_alone(server) -> None:
    observations = [make_obs(20 + i) for i in range(3)]

    def run(policy: PolicyClient) -> list:
        return [(policy.act_keypose(obs).position, policy.act_dense(obs).actions) for obs in observations]

    with PolicyClient(server.address, token=TOKEN) as a, PolicyClient(server.address, token=TOKEN) as b:
        a.reset(seed=1)
        alone_a = run(a)
        b.reset(seed=2)
        alone_b = run(b)
        a.reset(seed=1)
        b.reset(seed=2)
        assert a.session_id != b.session_id
        interleaved_a, interleaved_b = [], []
        for obs in observations:  # a keypose, b keypose, b dense, a dense
            position_a = a.act_keypose(obs).position
            interleaved_b.append((b.act_keypose(obs).position, b.act_dense(obs).actions))
            interleaved_a.append((position_a, a.act_dense(obs).actions))
    for alone, interleaved in ((alone_a, interleaved_a), (alone_b, interleaved_b)):
        for (p1, c1), (p2, c2) in zip(alone, interleaved):
            np.testing.assert_array_equal(p1, p2)
            np.testing.assert_array_equal(c1, c2)
    assert not np.array_equal(alone_a[0][1], alone_b[0][1])  # different seeds, different noise


def test_eight_concurrent_clients_equal_sequential_runs(server, local) -> None:
    """Concurrent calls share forward passes (see tests/test_policy_batching.py), so the answers
    equal the sequential ones up to float rounding of the batched products (on observations
    whose top-k saliency has a clear gap, so that rounding cannot change which points vote)."""
    keypose_policy, _ = local
    observations = [clear_keypose_obs(keypose_policy, 30 + 100 * i, salient=False)[0] for i in range(2)]

    def episode(seed: int) -> list[np.ndarray]:
        with PolicyClient(server.address, token=TOKEN, timeout_s=60.0) as policy:
            policy.reset(seed=seed)
            results = []
            for obs in observations:
                keypose = policy.act_keypose(obs)
                results += [keypose.position, keypose.quaternion, policy.act_dense(obs).actions]
            return results

    sequential = {seed: episode(seed) for seed in range(8)}
    concurrent: dict[int, list[np.ndarray]] = {}
    errors: list[BaseException] = []

    def worker(seed: int) -> None:
        try:
            concurrent[seed] = episode(seed)
        except BaseException as exc:  # reported below, not lost in the thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(seed,)) for seed in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors, errors
    for seed in range(8):
        for got, want in zip(concurrent[seed], sequential[seed]):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-4)


# --------------------------------------------------------------------------- modes and sessions


def test_every_act_names_its_mode_and_the_session_keeps_none(server, client) -> None:
    """The client (the agent) owns the mode: each Act is answered in the mode it asks for,
    whatever the previous answer predicted, and a session holds only its noise stream and the
    retry cache of its last answer."""
    obs = make_obs(40)
    session = client.reset(prompt="open the cabinet", seed=0)
    assert len(session) == 32  # a server-picked uuid
    first = client.act(obs, PolicyMode.KEYPOSE)
    assert isinstance(first, KeyposeAction) and first.next_mode is PolicyMode.DENSE
    # asked for keypose again although the last answer predicted dense, and dense twice
    # although the chunk hands back to keypose: the request decides
    assert isinstance(client.act(obs, "keypose"), KeyposeAction)
    for _ in range(2):
        chunk = client.act(obs, PolicyMode.DENSE)
        assert isinstance(chunk, DenseChunk) and chunk.next_mode is PolicyMode.KEYPOSE
    with pytest.raises(ValueError, match="keypose or dense"):
        client.act(obs, PolicyMode.TERMINATE)  # refused before sending: the agent ends episodes itself
    state = server.servicer.sessions.get(session)
    assert {f.name for f in dataclasses.fields(state)} == {
        "session_id",
        "generator",
        "last_sequence",
        "last_response",
        "lock",
    }
    assert state.last_sequence == 4
    assert client.reset(session_id="robot-7", seed=1) == "robot-7"
    assert server.servicer.sessions.get("robot-7").last_sequence == 0


def test_an_act_without_a_mode_is_refused_naming_the_field(server, client) -> None:
    """MODE_UNSPECIFIED -- what a client from before the Mode enum sends, its string ``mode``
    being the reserved field 3 now -- and MODE_TERMINATE are INVALID_ARGUMENT, never a decision."""
    session = client.reset(seed=3)
    observation = observation_message(make_obs(41), point_cloud=True)
    with open_channel(server.address, token=TOKEN) as channel:
        stub = policy_pb2_grpc.PolicyServiceStub(channel)
        unset = policy_pb2.ActRequest(session_id=session, observation=observation, sequence=1)
        code, details = _code_and_details(lambda: stub.Act(unset, timeout=10))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and details.startswith("policy_mode is required"), details
        # an old client's bytes: the same request with field 3 = "keypose" (a string, wire type 2)
        act_bytes = channel.unary_unary(
            "/homer.v1.PolicyService/Act",
            request_serializer=lambda raw: raw,
            response_deserializer=policy_pb2.ActResponse.FromString,
        )
        old = unset.SerializeToString() + b"\x1a\x07keypose"
        code, details = _code_and_details(lambda: act_bytes(old, timeout=10))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "policy_mode is required" in details, details
        assert "homer-client 0.2.0" in details and "'mode'" in details, details
        terminate = policy_pb2.ActRequest(
            session_id=session, observation=observation, policy_mode=policy_pb2.MODE_TERMINATE, sequence=1
        )
        code, details = _code_and_details(lambda: stub.Act(terminate, timeout=10))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "MODE_TERMINATE asks for no decision" in details, details
        # none of them was answered: sequence 1 is still free, and the session's first keypose follows
        assert server.servicer.sessions.get(session).last_sequence == 0
        unset.policy_mode = policy_pb2.MODE_KEYPOSE
        reply = stub.Act(unset, timeout=10)
        assert reply.policy_mode == policy_pb2.MODE_KEYPOSE and reply.next_policy_mode == policy_pb2.MODE_DENSE


def test_a_retried_act_is_answered_again_without_advancing_the_session(server, client) -> None:
    """A repeat of the last sequence (a retry after a lost reply) gets the same reply; the session's
    noise stream moves once; an older sequence is refused."""
    obs = make_obs(45)
    session = client.reset(seed=5)
    observation = observation_message(obs, point_cloud=False, cameras=CAMERAS)
    with open_channel(server.address, token=TOKEN) as channel:
        stub = policy_pb2_grpc.PolicyServiceStub(channel)

        def act(sequence: int) -> policy_pb2.ActResponse:
            request = policy_pb2.ActRequest(
                session_id=session, observation=observation, policy_mode=policy_pb2.MODE_DENSE, sequence=sequence
            )
            return stub.Act(request, timeout=30)

        first, repeated, second = act(1), act(1), act(2)
        assert repeated == first
        assert server.servicer.sessions.get(session).last_sequence == 2
        code, details = _code_and_details(lambda: act(1))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "older than" in details
    # the same seed without the repeat: the second chunk is the one after a single noise draw
    client.reset(seed=5)
    assert client.act_dense(obs).actions.tolist() == client_chunk_actions(first)
    assert client.act_dense(obs).actions.tolist() == client_chunk_actions(second)


def client_chunk_actions(reply: policy_pb2.ActResponse) -> list[list[float]]:
    """The chunk of a raw reply as ``PolicyClient`` decodes it (actions (n, 7))."""
    return PolicyClient._result(reply).actions.tolist()


def test_unknown_and_pushed_out_sessions_are_not_found(checkpoints, client) -> None:
    client.session_id = "no-such-session"
    code, details = _code_and_details(lambda: client.act_keypose(make_obs(0)))
    assert code == grpc.StatusCode.NOT_FOUND and "call Reset" in details, details
    servicer = PolicyServicer(load_policy(checkpoints / "keypose"), max_sessions=2)
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    try:
        with PolicyClient(running.address) as policy:
            oldest = policy.reset(seed=0)
            policy.reset(seed=1)
            newest = policy.reset(seed=2)
            policy.session_id = oldest
            code, details = _code_and_details(lambda: policy.act_keypose(make_obs(0)))
            assert code == grpc.StatusCode.NOT_FOUND and "2 most recently used" in details, details
            policy.session_id = newest
            assert isinstance(policy.act_keypose(make_obs(0)), KeyposeAction)
    finally:
        running.stop(grace=None)


def test_keypose_only_server_refuses_dense_with_failed_precondition(checkpoints) -> None:
    unconditioned = checkpoints / "keypose-plain"
    save_keypose(unconditioned, dataclasses.replace(KEYPOSE, conditioned=False))
    servicer = PolicyServicer(load_policy(unconditioned), keypose_checkpoint=str(unconditioned))
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    try:
        with PolicyClient(running.address) as policy:
            info = policy.info()
            assert not info.has_dense and not info.conditioned and info.dense_checkpoint == ""
            policy.reset()
            obs = make_obs(1)
            keypose = policy.act_keypose(obs)
            assert keypose.next_mode is PolicyMode.DENSE
            # an unconditioned model ignores the salient point
            np.testing.assert_array_equal(policy.act_keypose(obs, [0.1, 0.2, 0.3]).position, keypose.position)
            for call in (lambda: policy.act_dense(obs), lambda: policy.act(obs, "dense")):
                code, details = _code_and_details(call)
                assert code == grpc.StatusCode.FAILED_PRECONDITION and "--dense" in details, details
            assert isinstance(policy.act_keypose(obs), KeyposeAction)
    finally:
        running.stop(grace=None)


def test_servicer_refuses_swapped_policies(local) -> None:
    keypose, dense = local
    with pytest.raises(ValueError, match="must be a KeyposePolicy"):
        PolicyServicer(dense)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must be a DensePolicy"):
        PolicyServicer(keypose, keypose)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- bad requests


def test_bad_requests_get_clear_errors_and_the_server_keeps_serving(server, client, local) -> None:
    _, dense = local
    obs = make_obs(50)
    stub = policy_pb2_grpc.PolicyServiceStub(client._channel)
    session = client.reset(seed=9)

    def request(mode: str = "keypose", **overrides) -> policy_pb2.ActRequest:
        observation = observation_message(
            obs, point_cloud=mode == "keypose", cameras=CAMERAS if mode == "dense" else ()
        )
        fields = {"session_id": session, "observation": observation, "policy_mode": wire.policy_mode_to_proto(mode)}
        return policy_pb2.ActRequest(**(fields | overrides))

    def expect(bad: policy_pb2.ActRequest, code: grpc.StatusCode, *fragments: str) -> None:
        got, details = _code_and_details(lambda: stub.Act(bad, timeout=10))
        assert got == code, details
        for fragment in fragments:
            assert fragment in details, details
        assert stub.Act(request("keypose"), timeout=10).policy_mode == policy_pb2.MODE_KEYPOSE, "not answering"

    invalid = grpc.StatusCode.INVALID_ARGUMENT
    # cameras
    missing = request("dense")
    del missing.observation.frames[1]
    expect(missing, invalid, "cameras ['base1', 'wrist']", "missing ['wrist']")
    unknown = request("dense")
    unknown.observation.frames[1].name = "base2"
    expect(unknown, invalid, "unknown ['base2']", "missing ['wrist']")
    repeated = request("dense")
    repeated.observation.frames.add().CopyFrom(repeated.observation.frames[0])
    expect(repeated, invalid, "repeated ['base1']")
    # image sizes and bytes
    sizes = request("dense")
    sizes.observation.frames[1].rgb.CopyFrom(
        observation_message({**obs, "rgb": {"wrist": np.zeros((20, 30, 3), np.uint8)}}, cameras=("wrist",))
        .frames[0]
        .rgb
    )
    expect(sizes, invalid, "same height x width", "base1 40x48, wrist 20x30")
    garbage_image = request("dense")
    garbage_image.observation.frames[0].rgb.data = os.urandom(300)
    expect(garbage_image, invalid, "observation.frames[0] (base1).rgb", "cannot decode")
    # point cloud
    flat = request()
    flat.observation.point_cloud.CopyFrom(common_pb2.Tensor(dtype="float32", shape=[200, 3], data=b"\0" * 2400))
    expect(flat, invalid, "observation.point_cloud", "N x 6", "got [200, 3]")
    empty = request()
    empty.observation.point_cloud.CopyFrom(common_pb2.Tensor(dtype="float32", shape=[0, 6]))
    expect(empty, invalid, "N >= 1")
    doubles = request()
    doubles.observation.point_cloud.CopyFrom(common_pb2.Tensor(dtype="float64", shape=[1, 6], data=b"\0" * 48))
    expect(doubles, invalid, "expected dtype float32, got float64")
    short = request()
    short.observation.point_cloud.data = short.observation.point_cloud.data[:-5]
    expect(short, invalid, "observation.point_cloud.data", "needs 4800 bytes, got 4795")
    pickled = request()
    pickled.observation.point_cloud.dtype = "object"
    expect(pickled, invalid, "observation.point_cloud.dtype", "'object'")
    nan_cloud = obs["point_cloud"].copy()
    nan_cloud[7, 2] = np.nan
    expect(_with_cloud(request(), nan_cloud), invalid, "non-finite", "point 7, column 2")
    bytes_color = obs["point_cloud"].copy()
    bytes_color[:, 3:] *= 255
    expect(_with_cloud(request(), bytes_color), invalid, "colours", "divide 8-bit colours by 255")
    # salient point, proprioception, mode, session
    bad_point = request()
    bad_point.observation.salient_point_world.extend([0.1, 0.2])
    expect(bad_point, invalid, "salient_point_world", "expected 3 values")
    nan_point = request()
    nan_point.observation.salient_point_world.extend([0.1, float("nan"), 0.3])
    expect(nan_point, invalid, "salient_point_world", "finite")
    nan_gripper = request()
    nan_gripper.observation.proprio.gripper_opening = float("nan")
    expect(nan_gripper, invalid, "gripper_opening", "finite")
    huge_gripper = request()  # finite as a double, infinite as the model's float32
    huge_gripper.observation.proprio.gripper_opening = 1e39
    expect(huge_gripper, invalid, "observation.proprio.gripper_opening", "[0, 1]")
    zero_quaternion = request()
    del zero_quaternion.observation.proprio.ee_pose_world.quaternion[:]
    zero_quaternion.observation.proprio.ee_pose_world.quaternion.extend([0.0, 0.0, 0.0, 0.0])
    expect(zero_quaternion, invalid, "ee_pose_world.quaternion", "norm")
    no_pose = request()
    no_pose.observation.proprio.ClearField("ee_pose_world")
    expect(no_pose, invalid, "ee_pose_world: missing")
    no_cloud = request()
    no_cloud.observation.ClearField("point_cloud")
    expect(no_cloud, invalid, "observation.point_cloud: missing")
    expect(request(policy_mode=7), invalid, "policy_mode: unknown homer.v1.Mode value 7")
    expect(request(policy_mode=policy_pb2.MODE_UNSPECIFIED), invalid, "policy_mode is required")
    keypose = policy_pb2.MODE_KEYPOSE
    expect(policy_pb2.ActRequest(session_id=session, policy_mode=keypose), invalid, "observation: missing")
    expect(policy_pb2.ActRequest(policy_mode=keypose, observation=request().observation), invalid, "call Reset first")
    bad_id = policy_pb2.ResetRequest(session_id=" padded ")
    code, details = _code_and_details(lambda: stub.Reset(bad_id, timeout=10))
    assert code == invalid and "session_id" in details, details
    # none of the refused dense requests drew noise: the first real chunk is the seed's first
    chunk = client.act_dense(obs)
    dense.reseed(9)
    expected = dense.predict(_images(obs), proprio_from_obs(obs))
    _assert_chunk_equals(chunk, expected.actions, expected.modes)


def _with_cloud(request: policy_pb2.ActRequest, cloud: np.ndarray) -> policy_pb2.ActRequest:
    request.observation.point_cloud.data = np.ascontiguousarray(cloud, dtype="<f4").tobytes()
    return request


# --------------------------------------------------------------------------- the agent, remote


def test_hybrid_agent_runs_the_same_remote_and_in_process(client, local) -> None:
    keypose, dense = local
    info = client.info()
    config = AgentConfig(cameras=info.cameras, execute_steps=info.chunk_execute_steps)

    def roll_out(agent: HybridAgent, steps: int = 30) -> list:
        obs = make_obs(60)
        log = []
        for _ in range(steps):
            action, step = agent.act(obs)
            log.append((step.mode, step.decision, None if action is None else action["ee_target_world"]))
            if action is None:
                break
            obs = {**obs, "ee_pose_world": action["ee_target_world"]}  # perfect tracking
        return log

    dense.reseed(5)
    in_process = roll_out(HybridAgent(keypose, dense, config))
    client.reset(seed=5)
    remote = roll_out(HybridAgent(RemoteKeypose(client), RemoteDense(client), config))
    modes = [mode for mode, _, _ in in_process]
    assert "keypose" in modes and "dense" in modes
    assert sum(decision for _, decision, _ in in_process) >= 3
    assert [(m, d) for m, d, _ in remote] == [(m, d) for m, d, _ in in_process]
    for (_, _, a), (_, _, b) in zip(remote, in_process):
        # measured poses travel unnormalised (bit-exact); dense rotations go through a quaternion
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_remote_dense_checks_the_stacked_images(client) -> None:
    client.reset()
    with pytest.raises(ValueError, match=r"expected \(2, H, W, 3\) for cameras \['base1', 'wrist'\]"):
        RemoteDense(client).predict(np.zeros((3, 8, 8, 3), np.uint8), np.zeros(8))


def test_a_dense_answer_is_read_as_base_arm_rows_only_when_every_step_has_a_base_delta() -> None:
    def answer(*base_deltas: list[float]) -> policy_pb2.ActResponse:
        reply = policy_pb2.ActResponse(policy_mode=policy_pb2.MODE_DENSE, next_policy_mode=policy_pb2.MODE_DENSE)
        for base_delta in base_deltas:
            reply.chunk.add(
                delta=wire.pose_to_proto([0.01, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], "delta"),
                gripper=1.0,
                next_policy_mode=policy_pb2.MODE_DENSE,
                base_delta=base_delta,
            )
        return reply

    whole_body = PolicyClient._result(answer([], []))
    assert whole_body.actions.shape == (2, 7)
    base_arm = PolicyClient._result(answer([0.1, -0.2, 0.3], [0.0, 0.0, 0.0]))
    assert base_arm.actions.shape == (2, 10)
    np.testing.assert_allclose(base_arm.actions[0], [0.1, -0.2, 0.3, 0.01, 0, 0, 0, 0, 0, 1.0])
    for bad in ([[0.1, 0.2], [0.1, 0.2]], [[0.1, 0.2, 0.3], []], [[float("nan"), 0.0, 0.0]]):
        with pytest.raises(ValueError, match="base_delta"):
            PolicyClient._result(answer(*bad))
    assert wire.control_form_from_proto(policy_pb2.CONTROL_FORM_UNSPECIFIED) is ControlForm.WHOLE_BODY
    with pytest.raises(ValueError, match="PolicyInfo.control: unknown"):
        wire.control_form_from_proto(7, "PolicyInfo.control")


def test_client_image_formats_errors_and_unreachable_server(server, free_port) -> None:
    obs = make_obs(70)
    chunks = {}
    for image_format in ("png", "raw", "jpeg"):
        with PolicyClient(server.address, token=TOKEN, image_format=image_format) as policy:
            policy.reset(seed=4)
            chunks[image_format] = policy.act_dense(obs).actions
    np.testing.assert_array_equal(chunks["png"], chunks["raw"])  # both lossless
    assert chunks["jpeg"].shape == chunks["png"].shape
    with PolicyClient(server.address, token=TOKEN) as policy:
        with pytest.raises(RuntimeError, match="call reset"):
            policy.act_keypose(obs)
        policy.reset()
        with pytest.raises(ValueError, match="obs\\['rgb'\\] has no 'wrist' frame"):
            policy.act_dense({**obs, "rgb": {"base1": obs["rgb"]["base1"]}})
        with pytest.raises(ValueError, match="gripper_opening"):
            policy.act_keypose({k: v for k, v in obs.items() if k != "gripper_opening"})
        with pytest.raises(ValueError, match="unknown mode 'teleport'"):
            policy.act(obs, mode="teleport")
    with pytest.raises(ValueError, match="image_format"):
        PolicyClient(server.address, image_format="bmp")
    with PolicyClient(f"127.0.0.1:{free_port}", timeout_s=0.5, retry_deadline_s=0.3) as nobody:
        code, _ = _code_and_details(lambda: nobody.reset())
        assert code == grpc.StatusCode.UNAVAILABLE  # retried, then given up: never hangs


# --------------------------------------------------------------------------- CLI and imports


def test_cli_serve_answers_health_and_refuses_the_wrong_kind(checkpoints) -> None:
    env = {**os.environ, "HOMER_TOKEN": TOKEN}
    refused = subprocess.run(
        [sys.executable, "-m", "homer.cli", "policy", "serve", "--port", "0", "--keypose", str(checkpoints / "dense")],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert refused.returncode == 2, refused.stderr
    assert "holds a dense policy checkpoint, not a keypose one (pass it to --dense)" in refused.stderr
    serve = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "homer.cli",
            "policy",
            "serve",
            "--port",
            "0",
            "--policy",
            str(checkpoints),
            "--device",
            "cpu",
            "--threads",
            "1",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        address, lines = None, []
        for line in serve.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith("serving "):
                assert line.startswith(f"serving {SERVICE_NAME} on 127.0.0.1:"), line
                address = line.split(" on ")[1].split()[0]
                break
        assert address, "".join(lines)
        with open_channel(address) as channel:
            wait_for_health(channel, SERVICE_NAME, timeout_s=10.0)
        with PolicyClient(address, token=TOKEN) as policy:
            info = policy.info()
            assert info.keypose_checkpoint == str(checkpoints / "keypose") and info.cameras == CAMERAS
            policy.reset(seed=1)
            assert len(policy.act_dense(make_obs(0)).actions) == 8
    finally:
        serve.terminate()
        serve.wait(timeout=10)
    assert serve.returncode == 0
    # the shutdown line clients/bench/loadtest.py reads (stdout; log lines carry a time first)
    rest = serve.stdout.read().splitlines()  # type: ignore[union-attr]
    sizes = [json.loads(line[len(BATCH_SIZES_PREFIX) :]) for line in rest if line.startswith(BATCH_SIZES_PREFIX)]
    assert sizes == [{"dense": {"1": 1}, "keypose": {}}], rest


def test_client_import_does_not_pull_torch() -> None:
    code = (
        "import sys, homer_client.policy; "
        "heavy = sorted(m for m in ('torch', 'mujoco', 'mink', 'transformers') if m in sys.modules); "
        "print(heavy); sys.exit(1 if heavy else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
