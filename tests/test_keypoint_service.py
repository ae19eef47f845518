"""The keypoint gRPC server on a free port, through real channels: every backend, the token,
bad requests (and that the server keeps serving after each), health and reflection, the CLI."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import build_server
from homer_client.channel import open_channel, wait_for_health
from homer_client.geometry import pose_to_matrix, quat_from_rotvec
from homer_client.keypoints import KeypointClient, build_request
from homer_client.v1 import common_pb2, keypoint_pb2_grpc

from homer_keypoints.backends import BackendOptions, BackendRegistry
from homer_keypoints.backproject import pixels_to_world

REPO = pathlib.Path(__file__).resolve().parents[1]
STUB_DIR = REPO / "tests" / "fixtures" / "molmo_stub"
TOKEN = "s3cret-keypoints"
H, W = 64, 96
K = np.array([[80.0, 0.0, (W - 1) / 2], [0.0, 80.0, (H - 1) / 2], [0.0, 0.0, 1.0]])
WORLD_FROM_CAMERA = pose_to_matrix([0.1, 0.2, 1.0], quat_from_rotvec([2.0, 0.3, 0.1]))
RED_PIXEL = (70, 20)  # (u, v): centre of the red patch


def _scene() -> dict:
    rgb = np.full((H, W, 3), 130, np.uint8)
    rgb[18:23, 68:73] = (220, 25, 25)  # red 5x5 patch centred on (70, 20)
    rgb[40:46, 10:16] = (25, 200, 40)  # green
    return {
        "name": "base1",
        "rgb": rgb,
        "depth": np.full((H, W), 1.2, np.float32),
        "intrinsics": K,
        "world_from_camera": WORLD_FROM_CAMERA,
    }


@pytest.fixture(scope="module")
def server():
    options = BackendOptions(molmo_model=str(STUB_DIR), device="cpu")
    servicer = KeypointServicer(BackendRegistry(["color", "molmo", "oracle"], options), "color")
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0, token=TOKEN)
    yield running
    running.stop(grace=None)


@pytest.fixture
def client(server):
    with KeypointClient(server.address, token=TOKEN, retry_deadline_s=2.0) as keypoints:
        yield keypoints


def _expected_red_world() -> np.ndarray:
    return pixels_to_world([RED_PIXEL[0]], [RED_PIXEL[1]], [1.2], K, WORLD_FROM_CAMERA)[0]


def test_color_backend_is_the_default(client) -> None:
    result = client.locate("point to the red cube", [_scene()])
    assert result.backend == "color" and result.inference_time_ms > 0
    (point,) = result.points
    assert point.camera == "base1"
    assert (point.u, point.v) == pytest.approx(RED_PIXEL, abs=0.1)
    np.testing.assert_allclose(point.point_world, _expected_red_world(), atol=0.003)
    assert result.raw_answer.startswith("<point x=")


def test_molmo_backend_through_the_stand_in(client) -> None:
    pytest.importorskip("transformers", reason="the molmo extra is not installed (pip install -e '.[molmo]')")
    result = client.locate("red cube", [_scene()], backend="molmo")
    assert result.backend == "molmo"
    (point,) = result.points
    assert "<point" in result.raw_answer and 'alt="red cube"' in result.raw_answer
    # the stand-in points at the first reddest pixel, the patch's top-left corner (68, 18)
    assert (point.u, point.v) == pytest.approx((68.0, 18.0), abs=0.1)
    np.testing.assert_allclose(
        point.point_world, pixels_to_world([68], [18], [1.2], K, WORLD_FROM_CAMERA)[0], atol=0.003
    )


def test_oracle_backend(client) -> None:
    segmentation = np.zeros((H, W), np.int32)
    segmentation[18:23, 68:73] = 7
    segmentation[40:46, 10:16] = 3
    result = client.locate("green cube", [_scene()], "oracle", [segmentation], {7: "red_cube", 3: "green_cube"})
    (point,) = result.points
    assert result.backend == "oracle"
    assert 10 <= point.u <= 15 and 40 <= point.v <= 45


def test_frames_without_depth_give_pixels_only(client) -> None:
    frame = {"name": "wrist", "rgb": _scene()["rgb"]}
    (point,) = client.locate("red cube", [frame]).points
    assert point.point_world is None and (point.u, point.v) == pytest.approx(RED_PIXEL, abs=0.1)


def _code_and_details(call) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details()


def test_token_is_required(server) -> None:
    for token in (None, "wrong"):
        with KeypointClient(server.address, token=token, retry_deadline_s=0.5) as anonymous:
            code, details = _code_and_details(lambda: anonymous.locate("red cube", [_scene()]))
        assert code == grpc.StatusCode.UNAUTHENTICATED, details


def test_bad_requests_get_clear_errors_and_the_server_keeps_serving(server, client) -> None:
    good = build_request("red cube", [_scene()])

    def expect(request, code: grpc.StatusCode, *fragments: str) -> None:
        got, details = _code_and_details(lambda: client.locate_request(request))
        assert got == code, details
        for fragment in fragments:
            assert fragment in details, details
        assert client.locate_request(good).points, "the server stopped answering after a bad request"

    wrong_shape = build_request("red cube", [_scene()])
    wrong_shape.frames[0].depth.CopyFrom(
        common_pb2.Tensor(dtype="float32", shape=[H, W + 1], data=np.ones((H, W + 1), np.float32).tobytes())
    )
    expect(wrong_shape, grpc.StatusCode.INVALID_ARGUMENT, "frames[0].depth", "height x width")

    garbage_image = build_request("red cube", [_scene()])
    garbage_image.frames[0].rgb.data = os.urandom(500)
    expect(garbage_image, grpc.StatusCode.INVALID_ARGUMENT, "frames[0].rgb", "cannot decode")

    short_tensor = build_request("red cube", [_scene()])
    short_tensor.frames[0].intrinsics.data = b"\x00" * 7
    expect(short_tensor, grpc.StatusCode.INVALID_ARGUMENT, "frames[0].intrinsics.data", "needs 72 bytes")

    not_rigid = build_request("red cube", [_scene()])
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])  # a scale, not a rotation
    not_rigid.frames[0].world_from_camera.data = scaled.tobytes()
    expect(not_rigid, grpc.StatusCode.INVALID_ARGUMENT, "world_from_camera", "not a rotation")

    partial = build_request("red cube", [{k: v for k, v in _scene().items() if k != "intrinsics"}])
    expect(partial, grpc.StatusCode.INVALID_ARGUMENT, "missing ['intrinsics']")

    expect(
        build_request("red cube", [_scene()], backend="sam2"),
        grpc.StatusCode.INVALID_ARGUMENT,
        "'sam2'",
        "available: color, molmo, oracle",
    )
    expect(build_request("   ", [_scene()]), grpc.StatusCode.INVALID_ARGUMENT, "prompt")
    expect(build_request("red cube", []), grpc.StatusCode.INVALID_ARGUMENT, "at least one camera frame")
    expect(build_request("red cube", [_scene(), _scene()]), grpc.StatusCode.INVALID_ARGUMENT, "appears twice")
    expect(build_request("red cube", [_scene()], backend="oracle"), grpc.StatusCode.INVALID_ARGUMENT, "segmentation")
    bad_segmentation = build_request("red cube", [_scene()], "oracle", [np.zeros((3, 3), np.int32)], {1: "red_cube"})
    expect(bad_segmentation, grpc.StatusCode.INVALID_ARGUMENT, "segmentation[0]", "got shape (3, 3)")

    holey = _scene()
    holey["depth"][10:30, 60:80] = np.nan  # no valid depth anywhere near the red patch
    expect(
        build_request("red cube", [holey]),
        grpc.StatusCode.FAILED_PRECONDITION,
        "no valid depth within 7x7 px",
        "camera 'base1'",
    )


def test_unavailable_molmo_is_failed_precondition_with_the_fix() -> None:
    registry = BackendRegistry(["color", "molmo"], BackendOptions(molmo_model="/nonexistent/molmo", device="cpu"))
    running = build_server([add_to_server(KeypointServicer(registry, "color"))], [SERVICE_NAME], port=0)
    try:
        with KeypointClient(running.address, retry_deadline_s=2.0) as keypoints:
            for _ in range(2):
                code, details = _code_and_details(lambda: keypoints.locate("red cube", [_scene()], backend="molmo"))
                assert code == grpc.StatusCode.FAILED_PRECONDITION
                assert "--model" in details or "pip install" in details, details
            assert keypoints.locate("red cube", [_scene()]).points  # still serving
    finally:
        running.stop(grace=None)


def test_health_and_reflection(server) -> None:
    with open_channel(server.address) as channel:  # health needs no token
        wait_for_health(channel, SERVICE_NAME, timeout_s=5.0)
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME))
        assert reply.status == health_pb2.HealthCheckResponse.SERVING
    with open_channel(server.address, token=TOKEN) as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        responses = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
        names = {service.name for response in responses for service in response.list_services_response.service}
        assert SERVICE_NAME in names
        assert keypoint_pb2_grpc.KeypointServiceStub(channel) is not None


def test_cli_serve_and_locate(tmp_path) -> None:
    from PIL import Image

    scene = _scene()
    Image.fromarray(scene["rgb"]).save(tmp_path / "img.png")
    np.save(tmp_path / "d.npy", scene["depth"])
    np.save(tmp_path / "T.npy", WORLD_FROM_CAMERA)
    env = {**os.environ, "HOMER_TOKEN": TOKEN}
    serve = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "homer.cli",
            "keypoints",
            "serve",
            "--port",
            "0",
            "--backend",
            "color",
            "--backends",
            "color,oracle",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        address = None
        lines = []
        for line in serve.stdout:  # type: ignore[union-attr]
            lines.append(line)
            if line.startswith("serving "):
                address = line.split(" on ")[1].split()[0]
                break
        assert address, "".join(lines)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "homer.cli",
                "keypoints",
                "locate",
                "--address",
                address,
                "--prompt",
                "red cube",
                "--image",
                str(tmp_path / "img.png"),
                "--depth",
                str(tmp_path / "d.npy"),
                "--intrinsics",
                f"{fx},{fy},{cx},{cy}",
                "--world-from-camera",
                str(tmp_path / "T.npy"),
            ],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert done.returncode == 0, done.stderr
        answer = json.loads(done.stdout)
        assert answer["backend"] == "color"
        np.testing.assert_allclose(answer["points"][0]["point_world"], _expected_red_world(), atol=0.003)
        refused = subprocess.run(
            [
                sys.executable,
                "-m",
                "homer.cli",
                "keypoints",
                "locate",
                "--address",
                address,
                "--prompt",
                "red cube",
                "--image",
                str(tmp_path / "img.png"),
                "--backend",
                "molmo",
            ],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert (
            refused.returncode == 1
            and "INVALID_ARGUMENT" in refused.stderr
            and "available: color, oracle" in refused.stderr
        )
    finally:
        serve.terminate()
        serve.wait(timeout=10)
