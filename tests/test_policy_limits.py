"""Size limits and input ranges of the policy server, each against a real server: oversized
strings and repeated fields get INVALID_ARGUMENT with a short message (never the string
echoed, never RESOURCE_EXHAUSTED), a missing or unknown mode too, out-of-range proprioception,
salient points and clouds get INVALID_ARGUMENT naming the field, evicted sessions are freed, and
INTERNAL is left for faults of the server itself."""

from __future__ import annotations

import dataclasses
import gc
import pathlib
import weakref

import grpc
import numpy as np
import pytest
import torch
from homer.services.policy.requests import MAX_FRAMES, MAX_WORKSPACE_M
from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server
from homer.services.server import build_server
from homer_client import wire
from homer_client.channel import open_channel
from homer_client.policy import observation_message
from homer_client.v1 import policy_pb2, policy_pb2_grpc

from homer_policy.checkpoint import load_policy
from tests.policy_observations import make_obs
from tests.tiny_policies import CAMERAS, save_tiny_policies

torch.set_num_threads(1)

INVALID = grpc.StatusCode.INVALID_ARGUMENT
HUGE = "x" * 100_000
SHORT_DETAILS = 400  # an error about a 100 KB string stays this short


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> pathlib.Path:
    return save_tiny_policies(tmp_path_factory.mktemp("policy"))


@pytest.fixture(scope="module")
def served(checkpoints):
    servicer = PolicyServicer(load_policy(checkpoints / "keypose"), load_policy(checkpoints / "dense"), max_sessions=4)
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    channel = open_channel(running.address)
    yield servicer, policy_pb2_grpc.PolicyServiceStub(channel)
    channel.close()
    running.stop(grace=None)
    servicer.close()


@pytest.fixture
def stub(served):
    return served[1]


@pytest.fixture
def session(stub) -> str:
    return stub.Reset(policy_pb2.ResetRequest(seed=1), timeout=10).session_id


def _act(session: str, mode: str = "keypose", obs: dict | None = None, salient=None) -> policy_pb2.ActRequest:
    obs = make_obs(0) if obs is None else obs
    observation = observation_message(
        obs, point_cloud=mode == "keypose", cameras=CAMERAS if mode == "dense" else (), salient_point=salient
    )
    return policy_pb2.ActRequest(
        session_id=session, observation=observation, policy_mode=wire.policy_mode_to_proto(mode)
    )


def _refused(call, code: grpc.StatusCode = INVALID, *fragments: str) -> str:
    with pytest.raises(grpc.RpcError) as info:
        call()
    details = info.value.details()
    assert info.value.code() == code, details
    for fragment in fragments:
        assert fragment in details, details
    return details


# --------------------------------------------------------------------------- sizes


def test_oversized_reset_strings_are_refused_briefly(stub) -> None:
    for request, fragments in (
        (policy_pb2.ResetRequest(session_id=HUGE), ("session_id", "at most 128")),
        (policy_pb2.ResetRequest(prompt=HUGE), ("prompt", f"at most {wire.MAX_PROMPT_CHARS}")),
        (policy_pb2.ResetRequest(session_id="bad\n" + "y" * 120), ("session_id", "printable")),
    ):
        details = _refused(lambda: stub.Reset(request, timeout=10), INVALID, *fragments)
        assert len(details) < SHORT_DETAILS, details
    longest = stub.Reset(
        policy_pb2.ResetRequest(session_id="r" * wire.MAX_NAME_CHARS, prompt="p" * wire.MAX_PROMPT_CHARS), timeout=10
    )
    assert longest.session_id == "r" * wire.MAX_NAME_CHARS


def test_oversized_act_strings_unknown_sessions_and_modes(stub, session) -> None:
    huge_id = _act(session)
    huge_id.session_id = HUGE
    assert len(_refused(lambda: stub.Act(huge_id, timeout=10), INVALID, "session_id", "at most 128")) < SHORT_DETAILS
    unknown = _act(session)
    unknown.session_id = "u" * wire.MAX_NAME_CHARS  # a valid id that no session has
    details = _refused(lambda: stub.Act(unknown, timeout=10), grpc.StatusCode.NOT_FOUND, "call Reset")
    assert len(details) < SHORT_DETAILS and "u" * 50 not in details, details
    for number, fragment in (
        (policy_pb2.MODE_UNSPECIFIED, "policy_mode is required"),
        (2**31 - 1, "policy_mode: unknown homer.v1.Mode value 2147483647"),
        (policy_pb2.MODE_TERMINATE, "MODE_TERMINATE asks for no decision"),
    ):
        request = _act(session)
        request.policy_mode = number
        assert len(_refused(lambda: stub.Act(request, timeout=10), INVALID, fragment)) < SHORT_DETAILS


def test_oversized_repeated_fields_are_refused_first(stub, session) -> None:
    def with_change(change, mode: str = "keypose") -> policy_pb2.ActRequest:
        request = _act(session, mode)
        change(request.observation)
        return request

    cases = [
        (
            lambda o: [o.frames.add(name=f"cam{i}") for i in range(MAX_FRAMES + 1)],
            "dense",
            f"at most {MAX_FRAMES} frames",
        ),
        (lambda o: setattr(o.frames[0], "name", HUGE), "dense", "observation.frames[0].name"),
        (
            lambda o: o.salient_point_world.extend([0.1] * 100_000),
            "keypose",
            "observation.salient_point_world: at most 3",
        ),
        (lambda o: o.proprio.q.extend([0.0] * 100_000), "keypose", "observation.proprio.q"),
        (lambda o: o.proprio.base_pose.extend([0.0] * 4), "keypose", "observation.proprio.base_pose"),
        (
            lambda o: o.proprio.ee_pose_world.position.extend([0.0] * 100_000),
            "keypose",
            "ee_pose_world.position: at most 3",
        ),
        (lambda o: o.point_cloud.shape.extend([1] * 10_000), "keypose", "observation.point_cloud.shape"),
        (lambda o: setattr(o.point_cloud, "dtype", HUGE), "keypose", "observation.point_cloud.dtype"),
    ]
    for change, mode, fragment in cases:
        request = with_change(change, mode)
        assert len(_refused(lambda: stub.Act(request, timeout=10), INVALID, fragment)) < SHORT_DETAILS
    unknown_camera = with_change(lambda o: setattr(o.frames[1], "name", "c" * wire.MAX_NAME_CHARS), "dense")
    details = _refused(lambda: stub.Act(unknown_camera, timeout=10), INVALID, "unknown", "missing ['wrist']")
    assert "c" * 50 not in details, details  # quoted as a short prefix
    assert stub.Act(_act(session), timeout=10).policy_mode == policy_pb2.MODE_KEYPOSE  # still serving


def test_bounded_prompts_are_accepted_and_evicted_sessions_freed(served, stub) -> None:
    servicer, _ = served
    first = stub.Reset(policy_pb2.ResetRequest(prompt="p" * wire.MAX_PROMPT_CHARS, seed=0), timeout=10).session_id
    stub.Act(_act(first, "dense"), timeout=30)  # the session now holds a reply and an advanced generator
    freed = weakref.ref(servicer.sessions.get(first))
    for seed in range(servicer.sessions.max_sessions):
        stub.Reset(policy_pb2.ResetRequest(prompt="q" * wire.MAX_PROMPT_CHARS, seed=seed), timeout=10)
    gc.collect()
    assert freed() is None, "a pushed-out session is still referenced"
    assert len(servicer.sessions) == servicer.sessions.max_sessions


# --------------------------------------------------------------------------- ranges


def _with_proprio(
    request: policy_pb2.ActRequest, position=None, quaternion=None, gripper=None
) -> policy_pb2.ActRequest:
    pose = request.observation.proprio.ee_pose_world
    if position is not None:
        del pose.position[:]
        pose.position.extend(position)
    if quaternion is not None:
        del pose.quaternion[:]
        pose.quaternion.extend(quaternion)
    if gripper is not None:
        request.observation.proprio.gripper_opening = gripper
    return request


@pytest.mark.parametrize("mode", ["keypose", "dense"])
def test_extreme_proprioception_is_refused_naming_the_field(stub, session, mode) -> None:
    field = "observation.proprio"
    cases = [
        ({"gripper": 1e38}, f"{field}.gripper_opening", "[0, 1]"),
        ({"gripper": -0.5}, f"{field}.gripper_opening", "[0, 1]"),
        ({"quaternion": [1e30, 0.0, 0.0, 0.0]}, f"{field}.ee_pose_world.quaternion", "unit"),
        ({"quaternion": [1.5, 0.0, 0.0, 0.0]}, f"{field}.ee_pose_world.quaternion", "norm"),
        ({"position": [0.5, 0.0, 1e30]}, f"{field}.ee_pose_world.position", f"{MAX_WORKSPACE_M:g} m"),
        ({"position": [MAX_WORKSPACE_M, 1.0, 0.0]}, f"{field}.ee_pose_world.position", "world origin"),
    ]
    for change, *fragments in cases:
        request = _with_proprio(_act(session, mode), **change)
        _refused(lambda: stub.Act(request, timeout=30), INVALID, *fragments)
    # in range, at the edges of the slack: answered
    near_edges = _with_proprio(
        _act(session, mode), position=[10.0, -5.0, 0.5], quaternion=[1.001, 0.0, 0.0, 0.0], gripper=1.0005
    )
    assert stub.Act(near_edges, timeout=30).policy_mode == wire.policy_mode_to_proto(mode)


def test_salient_point_and_cloud_must_lie_in_the_workspace(stub, session) -> None:
    _refused(
        lambda: stub.Act(_act(session, salient=[0.1, 0.2, 1e30]), timeout=10),
        INVALID,
        "observation.salient_point_world",
        "world origin",
    )
    obs = make_obs(1)
    far = obs["point_cloud"].copy()
    far[3, :3] = [0.0, 2e2, 0.0]
    _refused(
        lambda: stub.Act(_act(session, obs={**obs, "point_cloud": far}), timeout=10),
        INVALID,
        "observation.point_cloud",
        "1 points farther than",
        "point 3",
    )
    assert stub.Act(_act(session, salient=[0.5, 0.0, 0.4]), timeout=10).policy_mode == policy_pb2.MODE_KEYPOSE


def test_a_model_fault_is_internal(checkpoints, monkeypatch) -> None:
    keypose = load_policy(checkpoints / "keypose")
    servicer = PolicyServicer(keypose)
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    try:
        real = keypose.predict_batch

        def broken(*args, **kwargs):
            return [dataclasses.replace(p, position=np.full(3, np.nan)) for p in real(*args, **kwargs)]

        monkeypatch.setattr(keypose, "predict_batch", broken)
        with open_channel(running.address) as channel:
            stub = policy_pb2_grpc.PolicyServiceStub(channel)
            session = stub.Reset(policy_pb2.ResetRequest(), timeout=10).session_id
            _refused(lambda: stub.Act(_act(session), timeout=10), grpc.StatusCode.INTERNAL, "non-finite")
    finally:
        running.stop(grace=None)
        servicer.close()
