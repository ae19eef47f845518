"""What a keypoint server refuses, and how, against real servers on free ports: request limits
checked before decoding, long strings quoted short, a busy server that still answers health
checks, and a molmo backend without weights that fails at once without touching the network."""

from __future__ import annotations

import io
import os
import pathlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import RunningServer, build_server
from homer_client import wire
from homer_client.channel import open_channel
from homer_client.keypoints import KeypointClient, build_request
from homer_client.v1 import common_pb2, keypoint_pb2
from PIL import Image

from homer.cli import main as homer_main
from homer_keypoints.backends import BackendOptions, BackendRegistry, FrameAnswer
from homer_keypoints.locate import RequestLimits

REPO = pathlib.Path(__file__).resolve().parents[1]
LONG = "x" * 100_000


def _frame(name: str = "base1", size: tuple[int, int] = (48, 64)) -> dict:
    rgb = np.full((*size, 3), 120, np.uint8)
    rgb[10:20, 10:20] = (220, 20, 20)
    return {"name": name, "rgb": rgb}


def _serve(servicer: KeypointServicer) -> RunningServer:
    return build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)


@pytest.fixture(scope="module")
def server() -> Iterator[RunningServer]:
    limits = RequestLimits(max_frames=3, max_pixels=3 * 640 * 480)
    running = _serve(KeypointServicer(BackendRegistry(["color", "oracle"]), "color", limits=limits))
    yield running
    running.stop(grace=None)


def _refusal(address: str, request: keypoint_pb2.LocateRequest) -> tuple[grpc.StatusCode, str]:
    with KeypointClient(address, retry_deadline_s=0.0) as client:
        with pytest.raises(grpc.RpcError) as info:
            client.locate_request(request)
    return info.value.code(), info.value.details()


def _garbage_frames(count: int, height: int, width: int) -> list[common_pb2.CameraFrame]:
    """Frames whose headers claim ``height x width`` PNGs but whose bytes decode as nothing."""
    image = common_pb2.Image(format="png", width=width, height=height, data=os.urandom(64))
    return [common_pb2.CameraFrame(name=f"cam{i}", rgb=image) for i in range(count)]


def test_too_many_frames_are_refused_before_any_is_decoded(server) -> None:
    request = keypoint_pb2.LocateRequest(prompt="red cube", frames=_garbage_frames(96, 48, 64))
    code, details = _refusal(server.address, request)
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert "at most 3" in details and "--max-frames" in details and "got 96" in details
    assert "cannot decode" not in details  # refused from the count alone


def test_too_many_pixels_are_refused_before_any_is_decoded(server) -> None:
    code, details = _refusal(
        server.address, keypoint_pb2.LocateRequest(prompt="red", frames=_garbage_frames(2, 1200, 900))
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert "--max-pixels" in details and "2160000 pixels" in details and "cannot decode" not in details
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((4096, 4096, 3), np.uint8)).save(buffer, format="PNG")  # a small file, 16.7 M pixels
    black = common_pb2.Image(format="png", width=4096, height=4096, data=buffer.getvalue())
    request = keypoint_pb2.LocateRequest(prompt="red", frames=[common_pb2.CameraFrame(name="base1", rgb=black)])
    code, details = _refusal(server.address, request)
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "--max-pixels" in details and "4096x4096" in details
    with KeypointClient(server.address) as client:  # within the limits: answered
        assert client.locate("red cube", [_frame(f"c{i}", (480, 640)) for i in range(3)]).points


@pytest.mark.parametrize(
    ("field", "make", "fragment"),
    [
        ("prompt", lambda: build_request("red " + LONG, [_frame()]), f"prompt: at most {wire.MAX_PROMPT_CHARS}"),
        ("backend", lambda: build_request("red", [_frame()], backend=LONG), "backend: at most"),
        ("camera", lambda: build_request("red", [_frame(LONG)]), "frames[0].name: at most"),
        (
            "segment name",
            lambda: build_request("red", [_frame()], "oracle", [np.zeros((48, 64), np.int32)], {1: LONG}),
            "segment_names[1]: at most",
        ),
        (
            "segment count",
            lambda: build_request(
                "red", [_frame()], "oracle", [np.zeros((48, 64), np.int32)], {i: "cube" for i in range(2000)}
            ),
            "segment_names: at most 1024",
        ),
        (
            "segmentations",
            lambda: build_request("red", [_frame()], "oracle", [np.zeros((48, 64), np.int32)] * 2, {1: "cube"}),
            "expected one per frame (1), got 2",
        ),
        ("format", lambda: _with_format(LONG), "frames[0].rgb.format"),
    ],
)
def test_long_strings_and_long_fields_are_invalid_argument_quoted_short(server, field, make, fragment) -> None:
    code, details = _refusal(server.address, make())
    assert code == grpc.StatusCode.INVALID_ARGUMENT, (field, code, details[:200])
    assert fragment in details and len(details) < 400, (field, details[:400])


def _with_format(image_format: str) -> keypoint_pb2.LocateRequest:
    request = build_request("red", [_frame()])
    request.frames[0].rgb.format = image_format
    return request


def test_an_unknown_backend_of_100_kb_is_quoted_by_a_short_prefix(server) -> None:
    code, details = _refusal(server.address, build_request("red", [_frame()], backend="sam" * 40))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert "available: color, oracle" in details and "(120 characters)" in details and len(details) < 300


class _GatedBackend:
    """A color stand-in that answers only once ``gate`` is set, to hold a call in flight."""

    name = "color"

    def __init__(self) -> None:
        self.gate = threading.Event()

    def answer(self, prompt, frames, segment_names) -> list[FrameAnswer]:
        self.gate.wait(timeout=30.0)
        return [FrameAnswer(frame.name, "There are none.") for frame in frames]


def _wait_until(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    give_up = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < give_up, "condition not reached"
        time.sleep(0.01)


def _health(address: str, timeout_s: float) -> int:
    with open_channel(address) as channel:
        request = health_pb2.HealthCheckRequest(service=SERVICE_NAME)
        return health_pb2_grpc.HealthStub(channel).Check(request, timeout=timeout_s).status


def test_a_busy_server_refuses_beyond_max_concurrent_and_still_answers_health() -> None:
    registry = BackendRegistry(["color"])
    gated = _GatedBackend()
    registry.get = lambda name: gated  # type: ignore[method-assign]
    servicer = KeypointServicer(registry, "color", max_concurrent=2)
    running = _serve(servicer)
    results: list[object] = []
    try:

        def call() -> None:
            with KeypointClient(running.address, timeout_s=30.0) as client:
                results.append(client.locate("red", [_frame()]))

        threads = [threading.Thread(target=call) for _ in range(2)]
        for thread in threads:
            thread.start()
        _wait_until(lambda: servicer.in_flight == 2)
        code, details = _refusal(running.address, build_request("red", [_frame()]))
        assert (
            code == grpc.StatusCode.RESOURCE_EXHAUSTED and details.startswith("busy:") and "--max-concurrent" in details
        )
        assert _health(running.address, timeout_s=10.0) == health_pb2.HealthCheckResponse.SERVING
        patient = threading.Thread(target=call)  # a client that retries "busy" within its deadline
        patient.start()
        _wait_until(lambda: servicer.refused_busy >= 2)
        gated.gate.set()
        for thread in (*threads, patient):
            thread.join(timeout=30.0)
        assert len(results) == 3 and servicer.in_flight == 0
    finally:
        gated.gate.set()
        running.stop(grace=None)


def test_health_answers_while_eight_heavy_requests_are_in_flight() -> None:
    servicer = KeypointServicer(BackendRegistry(["color"]), "color")
    running = _serve(servicer)
    rng = np.random.default_rng(0)
    noise = [{"name": f"cam{i}", "rgb": rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)} for i in range(8)]
    heavy = build_request("red or green or blue cube", noise, image_format="raw")
    codes: list[grpc.StatusCode] = []
    try:

        def call() -> None:
            with KeypointClient(running.address, timeout_s=120.0) as client:
                try:
                    client.locate_request(heavy)
                    codes.append(grpc.StatusCode.OK)
                except grpc.RpcError as exc:
                    codes.append(exc.code())

        threads = [threading.Thread(target=call) for _ in range(8)]
        for thread in threads:
            thread.start()
        _wait_until(lambda: servicer.in_flight > 0 or len(codes) == 8)
        assert _health(running.address, timeout_s=10.0) == health_pb2.HealthCheckResponse.SERVING
        for thread in threads:
            thread.join(timeout=120.0)
        assert len(codes) == 8 and set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
        assert grpc.StatusCode.OK in codes
    finally:
        running.stop(grace=None)


def test_molmo_without_weights_fails_at_once_and_never_reaches_for_the_network(monkeypatch) -> None:
    pytest.importorskip("transformers", reason="the molmo extra is not installed (pip install -e '.[molmo]')")
    attempts: list[object] = []

    def no_network(self, address, *args, **kwargs):
        attempts.append(address)
        raise OSError("this test allows no network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    options = BackendOptions(molmo_model="homer-tests/never-downloaded", device="cpu")
    running = _serve(KeypointServicer(BackendRegistry(["color", "molmo"], options), "color"))
    try:
        for _ in range(2):
            code, details = _refusal(running.address, build_request("red", [_frame()], backend="molmo"))
            assert code == grpc.StatusCode.FAILED_PRECONDITION
            assert "homer-tests/never-downloaded" in details and "--allow-download" in details
        assert attempts == []
    finally:
        running.stop(grace=None)


def test_serve_with_preload_exits_non_zero_naming_the_weight_folder(tmp_path) -> None:
    folder = tmp_path / "Molmo-7B-D-0924"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "homer.cli",
            "keypoints",
            "serve",
            "--port",
            "0",
            "--backend",
            "molmo",
            "--model",
            str(folder),
            "--device",
            "cpu",
            "--preload",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2, done.stdout + done.stderr
    assert str(folder) in done.stderr and "serving" not in done.stdout


def test_molmo_is_offered_only_when_asked_for() -> None:
    serve = subprocess.Popen(
        [sys.executable, "-m", "homer.cli", "keypoints", "serve", "--port", "0", "--backend", "color"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        for line in serve.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith("serving "):
                break
        # a log line (time, level, logger: message) on stderr, merged into stdout here
        assert any(
            line.endswith(" INFO homer.services.keypoints.cli: keypoint backends: color, oracle (default: color)\n")
            for line in lines
        ), lines
        address = lines[-1].split(" on ")[1].split()[0]
        code, details = _refusal(address, build_request("red", [_frame()], backend="molmo"))
        assert code == grpc.StatusCode.INVALID_ARGUMENT and "available: color, oracle" in details
    finally:
        serve.terminate()
        serve.wait(timeout=10)


def test_serve_refuses_max_concurrent_that_leaves_no_thread_for_health(capsys) -> None:
    assert homer_main(["keypoints", "serve", "--port", "0", "--max-workers", "4", "--max-concurrent", "4"]) == 2
    assert "--max-concurrent must be in 1..--max-workers - 1 = 3" in capsys.readouterr().err
