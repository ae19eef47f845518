"""The WBC gRPC service: the real controller behind a real server on a free port, real channels."""

from __future__ import annotations

import math
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from homer.services import healthcheck
from homer.services.server import RunningServer, build_server
from homer.services.wbc.server import SERVICE_NAME, WholeBodyControllerServicer, add_to_server, controller_factory
from homer_client import wire
from homer_client.channel import open_channel, wait_for_health
from homer_client.v1 import common_pb2, wbc_pb2, wbc_pb2_grpc
from homer_client.wbc import WbcClient

from homer.certificates import write_self_signed
from homer_wbc.controller import WholeBodyController
from homer_wbc.robot_model import CONTROLLED_JOINTS, EE_SITE, RETRACT_Q, load_robot_model

REPO = pathlib.Path(__file__).resolve().parents[1]
TOKEN = "correct-horse-battery-staple"


@pytest.fixture(scope="module")
def model():
    return load_robot_model()


@pytest.fixture(scope="module")
def controller(model) -> WholeBodyController:
    """A controller of our own, to compare the service's answers with."""
    return WholeBodyController(model)


@pytest.fixture(scope="module")
def servicer(model) -> WholeBodyControllerServicer:
    return WholeBodyControllerServicer(controller_factory(model))


def _serve(servicer: WholeBodyControllerServicer, **kwargs) -> RunningServer:
    return build_server([add_to_server(servicer)], [SERVICE_NAME], port=0, **kwargs)


@pytest.fixture(scope="module")
def server(servicer) -> Iterator[RunningServer]:
    running = _serve(servicer)
    yield running
    running.stop(grace=None)


@pytest.fixture(scope="module")
def stub(server) -> Iterator[wbc_pb2_grpc.WholeBodyControllerStub]:
    channel = open_channel(server.address)
    yield wbc_pb2_grpc.WholeBodyControllerStub(channel)
    channel.close()


def _ee_start(controller: WholeBodyController) -> tuple[np.ndarray, np.ndarray]:
    position, quaternion = controller.ee_pose(np.asarray(controller.retract_q))
    return np.asarray(position, dtype=float), np.asarray(quaternion, dtype=float)


def _valid_request(
    controller: WholeBodyController, offset=(0.3, 0.0, 0.0), mode: str = "whole_body"
) -> wbc_pb2.SolveRequest:
    position, quaternion = _ee_start(controller)
    return wbc_pb2.SolveRequest(
        q=list(controller.retract_q),
        target=common_pb2.Pose(position=list(position + np.asarray(offset)), quaternion=list(quaternion)),
        control_mode=wire.control_mode_to_proto(mode),
    )


# --------------------------------------------------------------------------- health and reflection


def test_health_serving(server) -> None:
    channel = open_channel(server.address)
    try:
        wait_for_health(channel, timeout_s=5)
        health = health_pb2_grpc.HealthStub(channel)
        for name in ("", SERVICE_NAME):
            reply = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=5)
            assert reply.status == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as info:
            health.Check(health_pb2.HealthCheckRequest(service="homer.v1.Nope"), timeout=5)
        assert info.value.code() == grpc.StatusCode.NOT_FOUND
        with pytest.raises(grpc.RpcError):
            wait_for_health(channel, service="homer.v1.Nope", timeout_s=5)
    finally:
        channel.close()


def test_reflection_lists_the_services(server) -> None:
    channel = open_channel(server.address)
    try:
        database = ProtoReflectionDescriptorDatabase(channel)
        services = set(database.get_services())
        assert {SERVICE_NAME, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"} <= services
        solve = DescriptorPool(database).FindServiceByName(SERVICE_NAME).FindMethodByName("Solve")
        assert solve.input_type.full_name == "homer.v1.SolveRequest"
        assert [f.name for f in solve.input_type.fields] == ["q", "target", "control_mode"]
    finally:
        channel.close()


# --------------------------------------------------------------------------- GetInfo and Solve


def test_get_info_matches_the_controller(stub, controller) -> None:
    info = stub.GetInfo(wbc_pb2.GetInfoRequest(), timeout=5)
    assert tuple(info.joint_names) == tuple(controller.joint_names) == CONTROLLED_JOINTS
    np.testing.assert_array_equal(info.lower, controller.lower)
    np.testing.assert_array_equal(info.upper, controller.upper)
    np.testing.assert_array_equal(info.retract_q, controller.retract_q)
    np.testing.assert_allclose(info.retract_q, RETRACT_Q)
    np.testing.assert_array_equal(info.velocity_limit, controller.velocity_limit)
    assert info.ee_site == controller.ee_site == EE_SITE
    assert info.dt == controller.dt > 0
    # the base slides and the continuous arm joints are unlimited; joint_2 is limited
    joint = {name: i for i, name in enumerate(info.joint_names)}
    for name in ("joint_x", "joint_y", "joint_1", "joint_3"):
        assert info.lower[joint[name]] == -math.inf and info.upper[joint[name]] == math.inf
    assert (
        math.isfinite(info.lower[joint["joint_2"]]) and info.lower[joint["joint_2"]] < 0 < info.upper[joint["joint_2"]]
    )


def test_solve_moves_toward_the_target_within_limits(stub, controller) -> None:
    info = stub.GetInfo(wbc_pb2.GetInfoRequest(), timeout=5)
    lower, upper = np.array(info.lower), np.array(info.upper)
    max_step = np.array(info.velocity_limit) * info.dt
    start_position, quaternion = _ee_start(controller)
    target_position = start_position + np.array([0.8, 0.2, -0.1])
    target = common_pb2.Pose(position=list(target_position), quaternion=list(quaternion))
    q = np.asarray(controller.retract_q, dtype=float)
    errors = []
    for _ in range(40):
        request = wbc_pb2.SolveRequest(q=list(q), target=target, control_mode=wbc_pb2.CONTROL_MODE_WHOLE_BODY)
        reply = stub.Solve(request, timeout=10)
        q_command = np.array(reply.q_command)
        assert q_command.shape == (10,)
        assert np.all(q_command >= lower - 1e-9) and np.all(q_command <= upper + 1e-9)
        assert np.all(np.abs(q_command - q) <= max_step * (1 + 1e-6) + 1e-9), "a joint moved faster than its limit"
        assert reply.solve_time_ms > 0 and reply.iterations >= 1
        # the reported error is the error at q_command
        position, _ = controller.ee_pose(q_command)
        assert abs(np.linalg.norm(np.asarray(position) - target_position) - reply.position_error_m) < 1e-6
        errors.append(reply.position_error_m)
        q = q_command
        if reply.converged:
            break
    assert errors[0] < np.linalg.norm(target_position - start_position)
    assert errors[-1] < 0.01, f"did not get within 1 cm of a reachable target: {errors[-1]:.4f} m"
    assert abs(q[0]) > 0.2, "the base should have driven toward a target 0.8 m ahead"


def test_arm_only_holds_the_base(stub, controller) -> None:
    request = _valid_request(controller, offset=(0.1, 0.0, -0.1), mode="arm_only")
    request.q[0:3] = [0.4, -0.3, 0.5]
    position, quaternion = controller.ee_pose(np.array(request.q))
    request.target.position[:] = list(np.asarray(position) + np.array([0.05, 0.05, -0.05]))
    reply = stub.Solve(request, timeout=10)
    np.testing.assert_array_equal(reply.q_command[:3], request.q[:3])
    assert np.any(np.abs(np.array(reply.q_command[3:]) - np.array(request.q[3:])) > 1e-4), "the arm did not move"


def test_concurrent_requests_match_sequential_answers(stub, controller) -> None:
    requests = [_valid_request(controller, offset=(0.1 * i, 0.05 * i, -0.02 * i)) for i in range(8)]
    sequential = [np.array(stub.Solve(r, timeout=10).q_command) for r in requests]
    with ThreadPoolExecutor(max_workers=8) as pool:
        parallel = list(pool.map(lambda r: np.array(stub.Solve(r, timeout=20).q_command), requests * 2))
    for i, q_command in enumerate(parallel):
        np.testing.assert_allclose(q_command, sequential[i % len(requests)], atol=1e-9)


# --------------------------------------------------------------------------- bad input


def _bad_requests(controller: WholeBodyController) -> list[tuple[str, wbc_pb2.SolveRequest, list[str]]]:
    def edited(**changes) -> wbc_pb2.SolveRequest:
        request = _valid_request(controller)
        for field, value in changes.items():
            if field == "q":
                del request.q[:]
                request.q.extend(value)
            elif field == "control_mode":
                request.control_mode = value
            else:
                getattr(request.target, field)[:] = value
        return request

    q = list(controller.retract_q)
    q_nan, q_inf, q_far = list(q), list(q), list(q)
    q_nan[4] = math.nan
    q_inf[0] = math.inf
    q_far[4] = 100.0  # joint_2, limited to +-2.25 rad
    no_target = _valid_request(controller)
    no_target.ClearField("target")
    return [
        ("short q", edited(q=q[:9]), ["q: expected 10 joint positions", "joint_x", "got 9"]),
        ("long q", edited(q=q + [0.0]), ["expected 10", "got 11"]),
        ("nan q", edited(q=q_nan), ["q[4] (joint_2) must be finite, got nan"]),
        ("inf q", edited(q=q_inf), ["q[0] (joint_x) must be finite, got inf"]),
        ("missing target", no_target, ["target: missing"]),
        ("nan position", edited(position=[0.5, math.nan, 0.5]), ["target.position[1] must be finite, got nan"]),
        ("inf quaternion", edited(quaternion=[1, 0, math.inf, 0]), ["target.quaternion[2] must be finite, got inf"]),
        ("zero quaternion", edited(quaternion=[0, 0, 0, 0]), ["target.quaternion", "got norm 0"]),
        ("tiny quaternion", edited(quaternion=[1e-12, 0, 0, 1e-12]), ["target.quaternion", "to be normalised"]),
        ("3-value quaternion", edited(quaternion=[0, 0, 1]), ["target.quaternion: expected 4 values, got 3"]),
        ("2-value position", edited(position=[0.5, 0.5]), ["target.position: expected 3 values, got 2"]),
        (
            "no control mode (an old client's string mode arrives so)",
            edited(control_mode=wbc_pb2.CONTROL_MODE_UNSPECIFIED),
            ["control_mode is required", "CONTROL_MODE_ARM_ONLY", "homer-client 0.2.0"],
        ),
        ("unknown control mode", edited(control_mode=7), ["control_mode: unknown homer.v1.ControlMode value 7"]),
        ("joint far outside its limits", edited(q=q_far), ["q[4] (joint_2) = 100 is outside its limits [-2.25, 2.25]"]),
        ("far target", edited(position=[100.0, 0.0, 0.5]), ["target:", "m from the base", "limit is 3 m"]),
    ]


def test_bad_inputs_are_invalid_argument_and_the_server_keeps_serving(stub, controller) -> None:
    good = _valid_request(controller)
    for name, request, words in _bad_requests(controller):
        with pytest.raises(grpc.RpcError) as info:
            stub.Solve(request, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
        for word in words:
            assert word in info.value.details(), f"{name}: {word!r} not in {info.value.details()!r}"
        assert len(stub.Solve(good, timeout=10).q_command) == 10, f"server stopped serving after {name}"


def test_an_old_clients_arm_only_request_is_refused_not_run_whole_body(server, controller) -> None:
    """Before the ControlMode enum, field 3 was the mode as a string; it is reserved now, so an old
    client's ``arm_only`` request arrives without control_mode and is refused, never solved as
    another mode."""
    request = _valid_request(controller)
    request.ClearField("control_mode")
    with open_channel(server.address) as channel:
        solve_bytes = channel.unary_unary(  # sends the bytes an old client sends
            "/homer.v1.WholeBodyController/Solve",
            request_serializer=lambda raw: raw,
            response_deserializer=wbc_pb2.SolveResponse.FromString,
        )
        with pytest.raises(grpc.RpcError) as info:
            solve_bytes(request.SerializeToString() + b"\x1a\x08arm_only", timeout=10)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert info.value.details().startswith("control_mode is required"), info.value.details()
    assert len(info.value.details()) < 300


def test_a_huge_but_valid_quaternion_is_normalised_without_overflow(stub, controller) -> None:
    """(1e200, 1e200, 0, 0) is the rotation (0.707, 0.707, 0, 0), not a zero quaternion."""
    huge = _valid_request(controller)
    huge.target.quaternion[:] = [1e200, 1e200, 0.0, 0.0]
    unit = _valid_request(controller)
    unit.target.quaternion[:] = [math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0]
    a, b = stub.Solve(huge, timeout=10), stub.Solve(unit, timeout=10)
    assert list(a.q_command) == list(b.q_command)
    assert a.orientation_error_rad == b.orientation_error_rad > 0.1  # a real orientation error to reduce


def test_a_joint_just_beyond_its_limit_gets_a_command_inside_the_limits(stub, controller) -> None:
    """Within one control step of its range a joint is brought back inside, as GetInfo's limits promise."""
    info = stub.GetInfo(wbc_pb2.GetInfoRequest(), timeout=10)
    lower, upper = np.asarray(info.lower), np.asarray(info.upper)
    step = np.asarray(info.velocity_limit) * info.dt
    for joint in np.flatnonzero(np.isfinite(upper)):
        for beyond in (upper[joint] + 0.999 * step[joint], lower[joint] - 0.999 * step[joint]):
            request = _valid_request(controller)
            request.q[joint] = beyond
            q_command = np.asarray(stub.Solve(request, timeout=10).q_command)
            assert np.all(q_command >= lower) and np.all(q_command <= upper), (info.joint_names[joint], beyond)
        request.q[joint] = upper[joint] + 1.001 * step[joint]
        with pytest.raises(grpc.RpcError) as refused:
            stub.Solve(request, timeout=10)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert f"({info.joint_names[joint]})" in refused.value.details()


def test_far_target_limit_follows_the_base(stub, controller) -> None:
    """The distance is measured from the base, so a base far from the origin may reach far targets."""
    request = _valid_request(controller)
    request.q[0] = 50.0
    request.target.position[0] += 50.0
    assert len(stub.Solve(request, timeout=10).q_command) == 10


def test_a_message_above_grpcs_4_mib_default_passes(stub) -> None:
    huge = wbc_pb2.SolveRequest(q=[0.0] * 600_000)
    assert huge.ByteSize() > 4 * 2**20
    with pytest.raises(grpc.RpcError) as info:
        stub.Solve(huge, timeout=20)
    # it reached the handler (not RESOURCE_EXHAUSTED at the transport) and was read in full
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "got 600000" in info.value.details()


def test_max_message_bytes_is_enforced(servicer, controller) -> None:
    running = _serve(servicer, max_message_bytes=2**20)
    channel = open_channel(running.address)
    try:
        stub = wbc_pb2_grpc.WholeBodyControllerStub(channel)
        with pytest.raises(grpc.RpcError) as info:
            stub.Solve(wbc_pb2.SolveRequest(q=[0.0] * 200_000), timeout=10)
        assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert len(stub.Solve(_valid_request(controller), timeout=10).q_command) == 10
    finally:
        channel.close()
        running.stop(grace=None)


def test_unexpected_errors_are_internal(model, controller) -> None:
    def broken_controller() -> WholeBodyController:
        wbc = WholeBodyController(model)
        wbc.solve = lambda *args, **kwargs: 1 / 0  # type: ignore[method-assign]
        return wbc

    running = _serve(WholeBodyControllerServicer(broken_controller))
    channel = open_channel(running.address)
    try:
        stub = wbc_pb2_grpc.WholeBodyControllerStub(channel)
        for _ in range(2):  # and keeps serving
            with pytest.raises(grpc.RpcError) as info:
                stub.Solve(_valid_request(controller), timeout=10)
            assert info.value.code() == grpc.StatusCode.INTERNAL
            assert "ZeroDivisionError: division by zero" in info.value.details()
        assert len(stub.GetInfo(wbc_pb2.GetInfoRequest(), timeout=5).joint_names) == 10
    finally:
        channel.close()
        running.stop(grace=None)


# --------------------------------------------------------------------------- token and TLS


def _reflection_services(channel: grpc.Channel) -> list[str]:
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    replies = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5)
    return [s.name for reply in replies for s in reply.list_services_response.service]


def test_token_authentication(servicer, controller) -> None:
    running = _serve(servicer, token=TOKEN)
    request = _valid_request(controller)
    channels = {
        name: open_channel(running.address, token=token)
        for name, token in (("none", None), ("wrong", "not-the-token"), ("right", TOKEN))
    }
    try:
        for name, expected in (("none", "missing 'authorization: Bearer <token>'"), ("wrong", "wrong token")):
            stub = wbc_pb2_grpc.WholeBodyControllerStub(channels[name])
            for call in (
                lambda: stub.Solve(request, timeout=5),
                lambda: stub.GetInfo(wbc_pb2.GetInfoRequest(), timeout=5),
                lambda: _reflection_services(channels[name]),
            ):
                with pytest.raises(grpc.RpcError) as info:
                    call()
                assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED, name
                assert expected in info.value.details()
            # health checks stay open (container probes have no secret)
            wait_for_health(channels[name], service=SERVICE_NAME, timeout_s=5)
        right = wbc_pb2_grpc.WholeBodyControllerStub(channels["right"])
        assert len(right.Solve(request, timeout=10).q_command) == 10
        assert SERVICE_NAME in _reflection_services(channels["right"])
        with WbcClient(running.address, token=TOKEN) as client:
            assert client.info().joint_names == CONTROLLED_JOINTS
    finally:
        for channel in channels.values():
            channel.close()
        running.stop(grace=None)


def test_tls(servicer, controller, tmp_path: pathlib.Path, capsys) -> None:
    cert_path, key_path = write_self_signed(tmp_path)
    running = _serve(servicer, token=TOKEN, tls_cert_path=cert_path, tls_key_path=key_path)
    try:
        assert running.tls
        with WbcClient(running.address, token=TOKEN, tls_ca_path=cert_path) as client:
            position, quaternion = _ee_start(controller)
            assert client.solve(controller.retract_q, position + [0.1, 0, 0], quaternion).q_command.shape == (10,)
        # a plaintext client cannot talk to a TLS server
        with WbcClient(running.address, token=TOKEN, retry_deadline_s=0.0) as plain:
            with pytest.raises(grpc.RpcError) as info:
                plain.info()
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
        # the container health check: over TLS with the root certificate, never in plaintext
        assert healthcheck.main([running.address, "--tls-ca", str(cert_path), "--timeout-s", "10"]) == 0
        capsys.readouterr()
        assert healthcheck.main([running.address, "--timeout-s", "2"]) == 1
        assert "speaks TLS: pass --tls-ca" in capsys.readouterr().out
    finally:
        running.stop(grace=None)
    with pytest.raises(ValueError, match="needs both"):
        _serve(servicer, tls_cert_path=cert_path)


def test_tls_files_that_are_swapped_missing_or_mismatched_are_named(servicer, tmp_path: pathlib.Path) -> None:
    cert_path, key_path = write_self_signed(tmp_path)
    (tmp_path / "other").mkdir()
    _, other_key = write_self_signed(tmp_path / "other")
    cases = [
        ((key_path, cert_path), "the two are swapped"),
        ((tmp_path / "absent.pem", key_path), "no such file"),
        ((key_path, key_path), "no PEM certificate"),
        ((cert_path, cert_path), "no PEM private key"),
        ((cert_path, other_key), "is not the private key of --tls-cert"),
    ]
    for (cert, key), words in cases:
        with pytest.raises(ValueError, match=words):
            _serve(servicer, tls_cert_path=cert, tls_key_path=key)


def test_the_health_check_says_why_a_server_is_not_serving(free_port, capsys) -> None:
    assert healthcheck.main([f"127.0.0.1:{free_port}", "--timeout-s", "1"]) == 1
    assert capsys.readouterr().out.startswith("NOT SERVING: UNAVAILABLE")


# --------------------------------------------------------------------------- the client


def test_client_solves_and_closes(server, controller) -> None:
    client = WbcClient(server.address)
    info = client.info()
    assert info.joint_names == CONTROLLED_JOINTS and info.lower.shape == (10,)
    position, quaternion = _ee_start(controller)
    solution = client.solve(info.retract_q, position + [0.2, 0.0, 0.0], quaternion, mode="whole_body")
    assert solution.q_command.shape == (10,)
    assert not np.allclose(solution.q_command, info.retract_q)
    assert solution.position_error_m < 0.2 - 1e-3, "one solve did not bring the end effector nearer the target"
    with pytest.raises(grpc.RpcError) as error:
        client.solve(info.retract_q[:5], position, quaternion)
    assert error.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(ValueError, match="target.quaternion"):
        client.solve(info.retract_q, position, [0, 0, 0, 0])  # refused before it is sent
    client.close()
    client.close()
    with pytest.raises(RuntimeError, match="closed"):
        client.info()


def test_client_retries_while_unavailable(servicer, free_port: int) -> None:
    started: list[RunningServer] = []
    starter = threading.Timer(0.7, lambda: started.append(_serve_on(servicer, free_port)))
    starter.start()
    try:
        with WbcClient(f"127.0.0.1:{free_port}", retry_deadline_s=20.0) as client:
            began = time.monotonic()
            assert client.info().joint_names == CONTROLLED_JOINTS
            assert time.monotonic() - began > 0.3  # it had to wait for the server
    finally:
        starter.join()
        for running in started:
            running.stop(grace=None)
    with WbcClient(f"127.0.0.1:{free_port}", timeout_s=0.5, retry_deadline_s=0.5) as client:
        with pytest.raises(grpc.RpcError) as info:
            client.info()
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE


def test_remote_controller_solves_ahead_with_the_answers_of_plain_calls(server, controller) -> None:
    """A solve sent ahead answers the next step only when that step asks for exactly it; the
    answers equal plain calls', and a step that asks for something else gets a plain call."""
    from homer.clients.remote import RemoteController

    position, quaternion = _ee_start(controller)
    targets = [np.concatenate([position + [0.02 * k, 0.01 * k, 0.0], quaternion]) for k in range(1, 6)]
    upcoming: list[np.ndarray | None] = []
    with WbcClient(server.address) as client:
        remote = RemoteController(client, dt=0.1, upcoming_target=lambda measured: upcoming[0] if upcoming else None)
        q = np.asarray(controller.retract_q, dtype=float)
        plain_q = q.copy()
        for k, target in enumerate(targets):
            upcoming[:] = [targets[k + 1]] if k + 1 < len(targets) else []
            answer = remote.solve(q, (target[:3], target[3:]))
            expected = client.solve(plain_q, target[:3], target[3:])
            np.testing.assert_array_equal(answer.q_command, expected.q_command)
            q = plain_q = answer.q_command
        assert remote.solved_ahead == len(targets) - 1
        # The next step was announced, but the step asks for another start: a plain call answers.
        upcoming[:] = [targets[0]]
        remote.solve(q, (targets[-1][:3], targets[-1][3:]))
        other = remote.solve(q + 0.01, (targets[0][:3], targets[0][3:]))
        np.testing.assert_array_equal(other.q_command, client.solve(q + 0.01, targets[0][:3], targets[0][3:]).q_command)
        assert remote.solved_ahead == len(targets) - 1
        remote.close()


def test_remote_controller_solves_ahead_once_the_physics_has_stepped(server, controller) -> None:
    """On a keypose's way the next target depends on the measured pose: the solve goes out when
    ``HomerEnv`` reports it (``after_physics``), and answers the step that asks for it."""
    from homer.clients.remote import RemoteController

    position, quaternion = _ee_start(controller)
    goal = np.concatenate([position + [0.3, 0.0, -0.1], quaternion])
    asked: list[np.ndarray | None] = []

    def upcoming(measured):
        asked.append(measured)
        return None if measured is None else np.concatenate([measured[:3] + 0.5 * (goal[:3] - measured[:3]), goal[3:]])

    with WbcClient(server.address) as client:
        remote = RemoteController(client, dt=0.1, upcoming_target=upcoming)
        q = np.asarray(controller.retract_q, dtype=float)
        measured = np.concatenate([position, quaternion])
        for _ in range(4):
            target = upcoming(measured)
            answer = remote.solve(q, (target[:3], target[3:]))
            np.testing.assert_array_equal(answer.q_command, client.solve(q, target[:3], target[3:]).q_command)
            q = answer.q_command
            measured = np.concatenate([measured[:3] + 0.3 * (target[:3] - measured[:3]), quaternion])  # "physics"
            remote.after_physics(measured)
        assert remote.solved_ahead == 3  # every step but the first
        assert sum(m is None for m in asked) == 4  # after each answer it asked first, without a measured pose
        remote.close()


def test_a_solve_sent_ahead_to_a_server_that_dies_fails_like_a_call(model, free_port: int) -> None:
    """The answer of a solve that was in flight when the server went away is a plain call with
    its retries: here, with no server coming back, a clear UNAVAILABLE within the retry
    deadline, not a hang."""
    from homer.clients.remote import RemoteController

    slow = threading.Event()

    class SlowServicer(WholeBodyControllerServicer):
        def Solve(self, request, context):  # noqa: N802 (gRPC's name)
            if slow.is_set():
                time.sleep(1.0)
            return super().Solve(request, context)

    running = _serve_on(SlowServicer(controller_factory(model)), free_port)
    reference = WholeBodyController(model)
    position, quaternion = _ee_start(reference)
    target = np.concatenate([position + [0.05, 0.0, 0.0], quaternion])
    with WbcClient(f"127.0.0.1:{free_port}", timeout_s=0.5, retry_deadline_s=1.0) as client:
        # The first step's answer comes at once; the solve it sends ahead is still being solved ...
        remote = RemoteController(client, dt=0.1, upcoming_target=lambda measured: (slow.set(), target)[1])
        first = remote.solve(np.asarray(reference.retract_q, float), (target[:3], target[3:]))
        running.stop(grace=None)  # ... when the server goes away
        began = time.monotonic()
        with pytest.raises(grpc.RpcError) as error:
            remote.solve(first.q_command, (target[:3], target[3:]))
        assert error.value.code() == grpc.StatusCode.UNAVAILABLE and "WBC service" in str(error.value)
        assert time.monotonic() - began < 5.0


def _serve_on(servicer: WholeBodyControllerServicer, port: int) -> RunningServer:
    return build_server([add_to_server(servicer)], [SERVICE_NAME], port=port)


# --------------------------------------------------------------------------- `homer wbc serve`


def test_homer_wbc_serve_subprocess(controller) -> None:
    env = dict(os.environ, HOMER_TOKEN=TOKEN)
    process = subprocess.Popen(
        [sys.executable, "-m", "homer.cli", "wbc", "serve", "--port", "0", "--solver", "daqp"],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = process.stdout.readline()
        assert line.startswith(f"serving {SERVICE_NAME} on 127.0.0.1:"), (
            line,
            process.stderr.read() if process.poll() is not None else "",
        )
        address = line.split(" on ", 1)[1].strip()
        with WbcClient(address, token=TOKEN) as client:
            info = client.info()
            np.testing.assert_array_equal(info.lower, controller.lower)
            position, quaternion = _ee_start(controller)
            assert client.solve(info.retract_q, position + [0.1, 0, 0], quaternion).q_command.shape == (10,)
        with WbcClient(address, token="wrong", retry_deadline_s=0) as client:
            with pytest.raises(grpc.RpcError) as error:
                client.info()
            assert error.value.code() == grpc.StatusCode.UNAUTHENTICATED
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=20) == 0
        assert process.stdout.read() == ""  # stdout carries the serving line only
        log = process.stderr.read()
        assert "INFO homer.services.server: shutting down" in log, log
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_homer_wbc_serve_reports_a_bad_model_path(tmp_path: pathlib.Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "homer.cli", "wbc", "serve", "--port", "0", "--model", str(tmp_path / "missing.xml")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "no MJCF file at" in result.stderr
