"""``homer bench keypoints``: what one ``Locate`` frame costs with the color backend, in-process and
through a real server on loopback, on a rendered scene and adversarial images (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import io
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from homer.clients.software import cpu_model
from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import build_server
from homer_client.channel import open_channel
from homer_client.keypoints import KeypointClient, build_request
from homer_client.v1 import common_pb2, keypoint_pb2
from PIL import Image

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_keypoints.backends import BackendRegistry, Frame
from homer_keypoints.locate import locate

GOAL_MS = 200.0
RED = (220, 20, 20)
LOAD_CLIENTS = 8
REFUSED_BACKOFF_S = 0.1


def _frame_size(text: str) -> tuple[int, int]:
    """``HxW`` -> ``(H, W)``."""
    try:
        height, width = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame size must be HxW, e.g. 480x640, got {text!r}") from None
    return height, width


@dataclass(frozen=True)
class KeypointBenchConfig:
    """What ``homer bench keypoints`` measures."""

    repeats: int = 10
    """timed calls per frame and mode"""
    size: tuple[int, int] = field(default=(480, 640), metadata=option(parse=_frame_size, metavar="HxW"))
    """frame size (default 480x640)"""
    load_s: float = 5.0
    """seconds of health checks under load"""


def register_bench(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "keypoints",
        help="keypoint service: per-frame Locate cost (color backend) on normal and adversarial frames",
        description="Time one Locate frame of the color backend on a rendered scene and on adversarial images, "
        "in-process and through a loopback server, and health checks under load; prints one JSON object.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, KeypointBenchConfig)
    parser.set_defaults(func=lambda args: run_bench(config_from_args(KeypointBenchConfig, args)))


def _scene(height: int, width: int) -> tuple[dict[str, Any], str]:
    """A base camera frame of ``cube_distractor`` (or a synthetic table scene) and where it came from."""
    try:
        # The simulator only for this frame: mink and rendering cost every ``homer`` command ~0.5 s to import.
        from homer.clients.sim.env import EnvConfig, HomerEnv

        env = HomerEnv("cube_distractor", EnvConfig(image_size=(height, width), cameras=("base1",), point_cloud=False))
        try:
            obs = env.reset(0)
        finally:
            env.close()
        frame = {key: obs[key]["base1"] for key in ("rgb", "depth", "intrinsics", "world_from_camera")}
        return {"name": "base1", **frame}, "cube_distractor render (base1)"
    except Exception as exc:  # noqa: BLE001 -- no GL here: a synthetic scene measures the same code
        rows, columns = np.mgrid[0:height, 0:width]
        rgb = np.full((height, width, 3), (150, 150, 160), np.uint8)
        for (r, c, half), colour in zip(
            [(200, 220, 30), (260, 420, 22), (330, 300, 26)], [(30, 190, 40), RED, (30, 60, 230)]
        ):
            rgb[(abs(rows - r) <= half) & (abs(columns - c) <= half)] = colour
        K = np.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]])
        frame = {
            "name": "base1",
            "rgb": rgb,
            "depth": np.full((height, width), 1.2, np.float32),
            "intrinsics": K,
            "world_from_camera": np.eye(4),
        }
        return frame, f"synthetic ({type(exc).__name__}: rendering unavailable)"


def adversarial_images(height: int, width: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The adversarial frames of the module docstring, by name."""
    rows, columns = np.mgrid[0:height, 0:width]
    checker = np.zeros((height, width, 3), np.uint8)
    checker[(rows + columns) % 2 == 0] = RED
    dots = np.zeros((height, width, 3), np.uint8)
    dots[::4, ::4] = RED
    squares = np.zeros((height, width, 3), np.uint8)
    squares[(rows % 14 < 11) & (columns % 14 < 11)] = RED
    return {
        "red_checkerboard": checker,
        "red_dots": dots,
        "red_squares": squares,
        "noise": np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8),
        "black": np.zeros((height, width, 3), np.uint8),
        "red": np.broadcast_to(np.array(RED, np.uint8), (height, width, 3)).copy(),
    }


def _timed(call: Callable[[], Any], repeats: int) -> tuple[dict[str, float], Any]:
    call()  # warm-up
    times, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = call()
        times.append(1000.0 * (time.perf_counter() - started))
    return _summary(times), result


def _summary(times_ms: list[float]) -> dict[str, float]:
    return {"p50": round(float(np.median(times_ms)), 2), "max": round(float(np.max(times_ms)), 2)}


def _frame_costs(frame: dict[str, Any], backend: Any, client: KeypointClient, repeats: int) -> dict[str, Any]:
    arrays = Frame(frame["name"], frame["rgb"], frame["depth"], frame["intrinsics"], frame["world_from_camera"])
    in_process, result = _timed(lambda: locate(backend, "red cube", [arrays]), repeats)
    request = build_request("red cube", [frame])
    computed: list[float] = []

    def remote() -> None:
        computed.append(client.locate_request(request).inference_time_ms)

    round_trip, _ = _timed(remote, repeats)
    return {
        "in_process_ms": in_process,
        "round_trip_ms": round_trip,
        "server_compute_ms": _summary(computed[1:]),
        "request_bytes": request.ByteSize(),
        "points": len(result.points),
    }


def _black_4096(backend: Any, client: KeypointClient) -> dict[str, Any]:
    black = Frame("base1", np.zeros((4096, 4096, 3), np.uint8))
    out: dict[str, Any] = {}
    for prompt in ("red", "black"):
        started = time.perf_counter()
        points = len(locate(backend, prompt, [black]).points)
        out[f"in_process_{prompt}_ms"] = round(1000.0 * (time.perf_counter() - started), 1)
        out[f"in_process_{prompt}_points"] = points
    buffer = io.BytesIO()
    Image.fromarray(black.rgb).save(buffer, format="PNG")
    image = common_pb2.Image(format="png", width=4096, height=4096, data=buffer.getvalue())
    request = keypoint_pb2.LocateRequest(prompt="red", frames=[common_pb2.CameraFrame(name="base1", rgb=image)])
    started = time.perf_counter()
    try:
        client.locate_request(request)
        out["server"] = "answered"
    except grpc.RpcError as exc:
        out["server"] = f"{exc.code().name}: {exc.details()[:120]}"  # type: ignore[attr-defined]
    out["server_ms"] = round(1000.0 * (time.perf_counter() - started), 1)
    out["png_bytes"] = len(image.data)
    return out


def _health_under_load(address: str, height: int, width: int, seconds: float) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    frames = [{"name": f"cam{i}", "rgb": rng.integers(0, 256, (height, width, 3), dtype=np.uint8)} for i in range(8)]
    heavy = build_request("red or green or blue cube", frames, image_format="raw")
    stop = threading.Event()
    outcomes: dict[str, int] = {}
    lock = threading.Lock()

    def load() -> None:
        with KeypointClient(address, timeout_s=120.0, retry_deadline_s=0.0) as client:
            while not stop.is_set():
                try:
                    client.locate_request(heavy)
                    name = "OK"
                except grpc.RpcError as exc:
                    name = exc.code().name  # type: ignore[attr-defined]
                    stop.wait(REFUSED_BACKOFF_S)  # a refused (busy) client waits before it tries again
                with lock:
                    outcomes[name] = outcomes.get(name, 0) + 1

    threads = [threading.Thread(target=load, daemon=True) for _ in range(LOAD_CLIENTS)]
    for thread in threads:
        thread.start()
    time.sleep(0.5)  # let the heavy calls arrive
    latencies: list[float] = []
    with open_channel(address) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        give_up = time.monotonic() + seconds
        while time.monotonic() < give_up:
            started = time.perf_counter()
            stub.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=30.0)
            latencies.append(1000.0 * (time.perf_counter() - started))
            time.sleep(0.05)
    stop.set()
    for thread in threads:
        thread.join(timeout=120.0)
    return {
        "heavy_clients": LOAD_CLIENTS,
        "heavy_request": "8 noise frames, raw, 3 colours",
        "health_ms": _summary(latencies),
        "health_checks": len(latencies),
        "heavy_outcomes": outcomes,
    }


def run_bench(config: KeypointBenchConfig) -> int:
    """Run the bench ``config`` describes and print its JSON result."""
    height, width = config.size
    scene, source = _scene(height, width)
    frames = {"scene": scene}
    for name, rgb in adversarial_images(height, width).items():
        frames[name] = {**scene, "rgb": rgb}
    backend = BackendRegistry(["color"]).get("color")
    servicer = KeypointServicer(BackendRegistry(["color"]), "color")
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0)
    try:
        with KeypointClient(running.address, timeout_s=120.0) as client:
            costs = {name: _frame_costs(frame, backend, client, config.repeats) for name, frame in frames.items()}
            large = _black_4096(backend, client)
        load = _health_under_load(running.address, height, width, config.load_s)
    finally:
        running.stop(grace=None)
    met = all(cost[key]["max"] <= GOAL_MS for cost in costs.values() for key in ("in_process_ms", "server_compute_ms"))
    print(
        json.dumps(
            {
                "cpu": cpu_model(),
                "frame": f"{height}x{width}",
                "scene_source": source,
                "prompt": "red cube",
                "repeats": config.repeats,
                "numeric": "uint8 tables + int32 hue for the mask; float64 blob statistics",
                "goal_ms": GOAL_MS,
                "met": met,
                "frames": costs,
                "black_4096": large,
                "health_under_load": load,
            },
            indent=1,
        )
    )
    return 0
