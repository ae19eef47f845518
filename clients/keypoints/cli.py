"""``homer keypoints locate`` (one query to a keypoint server, the answer as JSON on stdout) and
``homer keypoints annotate``: the client side of the ``keypoints`` group.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np
from homer.clients.keypoints.annotate import add_parser as add_annotate_parser
from homer_client.channel import token_or_env
from homer_client.keypoints import KeypointClient
from numpy.typing import NDArray
from PIL import Image

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option

DEFAULT_ADDRESS = "127.0.0.1:50052"


@dataclass(frozen=True)
class LocateConfig:
    """``homer keypoints locate``: the server, the prompt and one camera frame."""

    prompt: str = field(metadata=option(metavar="TEXT"))
    """what to point at, e.g. 'red cube'"""
    image: pathlib.Path = field(metadata=option(metavar="IMAGE"))
    """RGB image (PNG or JPEG)"""
    address: str = field(default=DEFAULT_ADDRESS, metadata=option(metavar="HOST:PORT"))
    """the keypoint server"""
    token: str | None = None
    """bearer token (default: $HOMER_TOKEN if set)"""
    tls_ca: pathlib.Path | None = field(default=None, metadata=option(metavar="PEM"))
    """root certificate to verify a TLS server"""
    camera: str = field(default="base1", metadata=option(metavar="NAME"))
    """the frame's camera name"""
    depth: pathlib.Path | None = field(default=None, metadata=option(metavar="D.npy"))
    """float depth in metres, H x W"""
    intrinsics: str | None = field(default=None, metadata=option(metavar="K"))
    """3x3 K.npy or fx,fy,cx,cy in pixels (needed with --depth)"""
    world_from_camera: pathlib.Path | None = field(default=None, metadata=option(metavar="T.npy"))
    """4x4 world_from_camera, OpenCV axes (default: identity)"""
    backend: str = field(default="", metadata=option(metavar="NAME"))
    """backend to ask (default: the server's)"""
    segmentation: pathlib.Path | None = field(default=None, metadata=option(metavar="S.npy"))
    """int32 H x W segment ids (oracle)"""
    segment_names: str | None = field(default=None, metadata=option(metavar="JSON"))
    """ids to names for the oracle, e.g. '{"3": "red_cube"}'"""
    timeout_s: float = field(default=60.0, metadata=option(metavar="S"))
    """call deadline in seconds"""


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """``homer keypoints locate`` and ``homer keypoints annotate``."""
    locate = sub.add_parser(
        "locate",
        help="ask a keypoint server once and print the answer as JSON",
        description="Ask a keypoint server where the prompt points in one frame; print the answer as JSON.",
        usage="%(prog)s --prompt TEXT --image IMAGE [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(locate, LocateConfig)
    locate.set_defaults(func=lambda args: run_locate(config_from_args(LocateConfig, args)))
    add_annotate_parser(sub)


def load_intrinsics(text: str) -> NDArray[np.float64]:
    """3x3 K from ``fx,fy,cx,cy`` (pixels) or from a ``.npy`` file."""
    parts = text.split(",")
    if len(parts) == 4:
        fx, fy, cx, cy = (float(part) for part in parts)
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return np.load(text, allow_pickle=False)


def _frame(config: LocateConfig) -> dict[str, Any]:
    rgb = np.asarray(Image.open(config.image).convert("RGB"), dtype=np.uint8)
    frame: dict[str, Any] = {"name": config.camera, "rgb": rgb}
    if config.depth is not None:
        if config.intrinsics is None:
            raise ValueError("--depth needs --intrinsics")
        frame["depth"] = np.load(config.depth, allow_pickle=False).astype(np.float32)
        frame["intrinsics"] = load_intrinsics(config.intrinsics)
        frame["world_from_camera"] = (
            np.load(config.world_from_camera, allow_pickle=False) if config.world_from_camera else np.eye(4)
        )
    return frame


def run_locate(config: LocateConfig) -> int:
    """0 with the answer printed; 2 for unreadable inputs or a refused request; 1 when the call failed."""
    try:
        frame = _frame(config)
        segmentation = None
        if config.segmentation is not None:
            segmentation = [np.load(config.segmentation, allow_pickle=False).astype(np.int32)]
        names = None
        if config.segment_names:
            names = {int(k): str(v) for k, v in json.loads(config.segment_names).items()}
    except (OSError, ValueError) as exc:
        print(f"homer keypoints locate: {exc}", file=sys.stderr)
        return 2
    tls_ca = str(config.tls_ca) if config.tls_ca is not None else None
    try:
        with KeypointClient(
            config.address, token=token_or_env(config.token), timeout_s=config.timeout_s, tls_ca_path=tls_ca
        ) as client:
            result = client.locate(config.prompt, [frame], config.backend, segmentation, names)
    except ValueError as exc:
        print(f"homer keypoints locate: {exc}", file=sys.stderr)
        return 2
    except grpc.RpcError as exc:
        print(f"homer keypoints locate: {exc.code().name}: {exc.details()}", file=sys.stderr)  # type: ignore[attr-defined]
        return 1
    print(json.dumps(result.to_json()))
    return 0
