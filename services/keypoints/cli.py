"""``homer keypoints serve``: the keypoint service (prompt and RGB-D frames -> pixels and 3D points).

Backends, MolMo's offline weights and the request limits: docs/services.md.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import typing
from dataclasses import dataclass, field
from typing import Literal

from homer.services.keypoints.server import DEFAULT_MAX_CONCURRENT, SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import ServerConfig, configure_logging, serve_until_signalled, start_server

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_keypoints.backends import BackendOptions, BackendRegistry, BackendUnavailableError
from homer_keypoints.backproject import DEFAULT_MAX_DEPTH_M, DEFAULT_WINDOW_PX
from homer_keypoints.locate import DEFAULT_MAX_FRAMES, DEFAULT_MAX_PIXELS, RequestLimits

_LOGGER = logging.getLogger(__name__)

DEFAULT_PORT = 50052
BackendChoice = Literal["auto", "color", "molmo", "oracle"]
BACKEND_CHOICES: tuple[str, ...] = typing.get_args(BackendChoice)
DEFAULT_BACKENDS = "color,oracle"


@dataclass(frozen=True)
class KeypointServeConfig:
    """``homer keypoints serve``: the backends, MolMo, depth look-up, request limits and the server."""

    backend: BackendChoice = field(default="auto", metadata=option(metavar="NAME"))
    """backend of requests naming none; auto = molmo on CUDA"""
    backends: str = field(default=DEFAULT_BACKENDS, metadata=option(metavar="LIST"))
    """more backends a request may name"""
    model: str = field(default="allenai/Molmo-7B-D-0924", metadata=option(metavar="PATH_OR_ID"))
    """MolMo weights folder or cached hub id"""
    device: Literal["auto", "cuda", "cpu"] = "auto"
    """where MolMo runs"""
    molmo_camera: str = field(default="base", metadata=option(metavar="CAMERA"))
    """cameras MolMo sees: base (base*), all, or one name"""
    depth_window_px: int = field(default=DEFAULT_WINDOW_PX, metadata=option(metavar="PX"))
    """odd window searched for a valid depth near a pixel"""
    max_depth_m: float = field(default=DEFAULT_MAX_DEPTH_M, metadata=option(metavar="M"))
    """depths beyond this count as missing"""
    preload: bool = False
    """build the default backend before serving (exit status 2 if it fails)"""
    allow_download: bool = False
    """let molmo download weights (default: offline, HF_HUB_OFFLINE=1)"""
    max_frames: int = field(default=DEFAULT_MAX_FRAMES, metadata=option(metavar="N"))
    """camera frames per request"""
    max_pixels: int = field(default=DEFAULT_MAX_PIXELS, metadata=option(metavar="N"))
    """RGB pixels per request, all frames together"""
    max_concurrent: int = field(default=DEFAULT_MAX_CONCURRENT, metadata=option(metavar="N"))
    """Locate calls answered at once; below --max-workers"""
    server: ServerConfig = field(default_factory=lambda: ServerConfig(port=DEFAULT_PORT))


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """``homer keypoints serve``."""
    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.KeypointService over gRPC",
        description="Serve the pointing backends; prints 'serving ... on HOST:PORT' once healthy.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(serve, KeypointServeConfig)
    serve.set_defaults(func=lambda args: run_serve(config_from_args(KeypointServeConfig, args)))


def default_backend(requested: str) -> str:
    """``requested``, or for ``"auto"`` molmo where torch sees a CUDA device, else color."""
    if requested != "auto":
        return requested
    try:
        import torch  # optional here, and heavy: only `--backend auto` needs it
    except ImportError:
        return "color"
    return "molmo" if torch.cuda.is_available() else "color"


def run_serve(config: KeypointServeConfig) -> int:
    """Serve until SIGINT/SIGTERM; 2 when the settings, a preloaded backend or the port are refused."""
    configure_logging(config.server.log_level)
    max_workers = config.server.max_workers
    if not 1 <= config.max_concurrent < max_workers:
        print(
            f"homer keypoints serve: --max-concurrent must be in 1..--max-workers - 1 = {max_workers - 1} "
            f"(a handler thread stays free for health checks), got {config.max_concurrent}",
            file=sys.stderr,
        )
        return 2
    if not config.allow_download:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")  # read by huggingface_hub when it is first imported
    enabled = [name.strip() for name in config.backends.split(",") if name.strip()]
    default = default_backend(config.backend)
    if default not in enabled:
        enabled.append(default)
    options = BackendOptions(
        molmo_model=config.model,
        device=config.device,
        molmo_camera=config.molmo_camera,
        max_depth_m=config.max_depth_m,
        allow_download=config.allow_download,
    )
    try:
        limits = RequestLimits(max_frames=config.max_frames, max_pixels=config.max_pixels)
        registry = BackendRegistry(enabled, options)
        servicer = KeypointServicer(
            registry,
            default,
            config.depth_window_px,
            config.max_depth_m,
            limits,
            max_concurrent=config.max_concurrent,
        )
        if config.preload:
            registry.get(default)
        running = start_server([add_to_server(servicer)], [SERVICE_NAME], config.server)
    except (ValueError, OSError, BackendUnavailableError) as exc:
        print(f"homer keypoints serve: {exc}", file=sys.stderr)
        return 2
    _LOGGER.info("keypoint backends: %s (default: %s)", ", ".join(registry.enabled), default)
    return serve_until_signalled(running)
