"""``homer keypoints serve`` (the keypoint service) and ``homer keypoints locate`` (one query).

``serve`` prints ``serving homer.v1.KeypointService on HOST:PORT`` once it answers health
checks (``--port 0`` picks a free port; read it from that line) and stops cleanly on
SIGINT/SIGTERM. Backends are built on first use; ``--preload`` builds the default one before
serving, so that a molmo server without weights exits with status 2 and a message naming the
weight folder (a container's health check then fails) instead of failing its first call. The
molmo backend is offered only where it is asked for (``--backend molmo``, ``--backend auto`` on
a CUDA machine, or ``--backends``); the server runs with ``HF_HUB_OFFLINE=1`` and never
downloads weights unless ``--allow-download``. Request limits: ``--max-frames``, ``--max-pixels``
(total RGB pixels of a request) and ``--max-concurrent`` (Locate calls answered at once; more
are refused with RESOURCE_EXHAUSTED, keeping a handler thread free for health checks).

``annotate`` stores the backend's point for every keypose step of a dataset, for HoMeR-Cond
training (``services/keypoints/annotate.py``).

``locate`` sends one image (PNG/JPEG), optionally with depth (``.npy``, metres, H x W),
intrinsics and pose, and prints the answer as one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

DEFAULT_PORT = 50052
BACKEND_CHOICES = ("auto", "color", "molmo", "oracle")
DEFAULT_BACKENDS = "color,oracle"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("keypoints", help="the keypoint service (prompted pixel -> 3D point)")
    sub = parser.add_subparsers(dest="keypoints_command", metavar="SUBCOMMAND")
    sub.required = True
    _add_serve(sub)
    _add_locate(sub)
    from homer.clients.keypoints.annotate import add_parser as add_annotate

    add_annotate(sub)


def _add_serve(sub: argparse._SubParsersAction) -> None:
    from homer.services.keypoints.server import DEFAULT_MAX_CONCURRENT
    from homer.services.server import add_server_arguments

    from homer_keypoints.backproject import DEFAULT_MAX_DEPTH_M, DEFAULT_WINDOW_PX
    from homer_keypoints.locate import DEFAULT_MAX_FRAMES, DEFAULT_MAX_PIXELS

    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.KeypointService over gRPC",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_server_arguments(serve, default_port=DEFAULT_PORT)
    group = serve.add_argument_group("keypoints")
    group.add_argument(
        "--backend",
        choices=BACKEND_CHOICES,
        default="auto",
        help="default backend for requests that name none; auto = molmo on a CUDA machine, else color "
        "(default: %(default)s)",
    )
    group.add_argument(
        "--backends",
        default=DEFAULT_BACKENDS,
        metavar="LIST",
        help="comma-separated backends a request may choose, besides the default one (default: %(default)s; "
        "add molmo to offer it; each is built on first use)",
    )
    group.add_argument(
        "--model",
        default="allenai/Molmo-7B-D-0924",
        metavar="PATH_OR_ID",
        help="MolMo weights: a local directory or a hub id already in the Hugging Face cache (default: %(default)s)",
    )
    group.add_argument(
        "--device", choices=("auto", "cuda", "cpu"), default="auto", help="where MolMo runs (default: %(default)s)"
    )
    group.add_argument(
        "--molmo-camera",
        default="base",
        metavar="base|all|NAME",
        help="frames MolMo is asked about: base = every base* camera (else all), all, or one camera name "
        "(default: %(default)s)",
    )
    group.add_argument(
        "--depth-window-px",
        type=int,
        default=DEFAULT_WINDOW_PX,
        help="odd window searched for the nearest valid depth when a pixel has none (default: %(default)d)",
    )
    group.add_argument(
        "--max-depth-m",
        type=float,
        default=DEFAULT_MAX_DEPTH_M,
        help="depths beyond this count as missing (default: %(default)g m)",
    )
    group.add_argument(
        "--preload",
        action="store_true",
        help="build the default backend before serving; exit with status 2 if it cannot be built",
    )
    group.add_argument(
        "--allow-download",
        action="store_true",
        help="let the molmo backend download weights from the Hugging Face hub (default: offline, HF_HUB_OFFLINE=1)",
    )
    group.add_argument(
        "--max-frames", type=int, default=DEFAULT_MAX_FRAMES, help="camera frames per request (default: %(default)d)"
    )
    group.add_argument(
        "--max-pixels",
        type=int,
        default=DEFAULT_MAX_PIXELS,
        help="RGB pixels per request, all frames together (default: %(default)d = 4 x 1280x720)",
    )
    group.add_argument(
        "--max-concurrent",
        type=int,
        default=DEFAULT_MAX_CONCURRENT,
        help="Locate calls answered at once, below --max-workers; more are refused with RESOURCE_EXHAUSTED "
        "(default: %(default)d)",
    )
    serve.set_defaults(func=run_serve)


def _add_locate(sub: argparse._SubParsersAction) -> None:
    locate = sub.add_parser("locate", help="ask a keypoint server once and print the answer as JSON")
    locate.add_argument(
        "--address", default=f"127.0.0.1:{DEFAULT_PORT}", help="server host:port (default: %(default)s)"
    )
    locate.add_argument("--token", default=None, help="bearer token (default: $HOMER_TOKEN if set)")
    locate.add_argument("--tls-ca", default=None, metavar="PEM", help="root certificate to verify a TLS server")
    locate.add_argument("--prompt", required=True, help="what to point at, e.g. 'red cube'")
    locate.add_argument("--image", required=True, type=pathlib.Path, help="RGB image (PNG or JPEG)")
    locate.add_argument("--camera", default="base1", help="the frame's camera name (default: %(default)s)")
    locate.add_argument("--depth", type=pathlib.Path, default=None, help=".npy float depth in metres, H x W")
    locate.add_argument(
        "--intrinsics",
        default=None,
        metavar="K.npy|fx,fy,cx,cy",
        help="3x3 K as .npy, or fx,fy,cx,cy in pixels (needed with --depth)",
    )
    locate.add_argument(
        "--world-from-camera",
        type=pathlib.Path,
        default=None,
        metavar="T.npy",
        help="4x4 world_from_camera (OpenCV axes) as .npy (default with --depth: identity, i.e. camera frame)",
    )
    locate.add_argument("--backend", default="", help="backend to ask (default: the server's)")
    locate.add_argument("--segmentation", type=pathlib.Path, default=None, help=".npy int32 H x W ids (oracle)")
    locate.add_argument(
        "--segment-names", default=None, metavar="JSON", help='ids to names for the oracle, e.g. \'{"3": "red_cube"}\''
    )
    locate.add_argument("--timeout-s", type=float, default=60.0, help="call deadline (default: %(default)g s)")
    locate.set_defaults(func=run_locate)


def _default_backend(requested: str) -> str:
    if requested != "auto":
        return requested
    try:
        import torch
    except ImportError:
        return "color"
    return "molmo" if torch.cuda.is_available() else "color"


def run_serve(args: argparse.Namespace) -> int:
    from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
    from homer.services.server import build_server, serve_until_signalled, server_kwargs_from_args

    from homer_keypoints.backends import BackendOptions, BackendRegistry, BackendUnavailableError
    from homer_keypoints.locate import RequestLimits

    if not 1 <= args.max_concurrent < args.max_workers:
        print(
            f"homer keypoints serve: --max-concurrent must be in 1..--max-workers - 1 = {args.max_workers - 1} "
            f"(a handler thread stays free for health checks), got {args.max_concurrent}",
            file=sys.stderr,
        )
        return 2
    if not args.allow_download:
        os.environ.setdefault("HF_HUB_OFFLINE", "1")  # read by huggingface_hub when it is first imported
    enabled = [name.strip() for name in args.backends.split(",") if name.strip()]
    default = _default_backend(args.backend)
    if default not in enabled:
        enabled.append(default)
    options = BackendOptions(
        molmo_model=args.model,
        device=args.device,
        molmo_camera=args.molmo_camera,
        max_depth_m=args.max_depth_m,
        allow_download=args.allow_download,
    )
    try:
        limits = RequestLimits(max_frames=args.max_frames, max_pixels=args.max_pixels)
        registry = BackendRegistry(enabled, options)
        servicer = KeypointServicer(
            registry, default, args.depth_window_px, args.max_depth_m, limits, max_concurrent=args.max_concurrent
        )
        if args.preload:
            registry.get(default)
        running = build_server([add_to_server(servicer)], [SERVICE_NAME], **server_kwargs_from_args(args))
    except (ValueError, OSError, BackendUnavailableError) as exc:
        print(f"homer keypoints serve: {exc}", file=sys.stderr)
        return 2
    print(f"keypoint backends: {', '.join(registry.enabled)} (default: {default})", flush=True)
    return serve_until_signalled(running)


def _load_intrinsics(text: str):  # -> np.ndarray
    import numpy as np

    parts = text.split(",")
    if len(parts) == 4:
        fx, fy, cx, cy = (float(part) for part in parts)
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return np.load(text, allow_pickle=False)


def run_locate(args: argparse.Namespace) -> int:
    import grpc
    import numpy as np
    from homer_client.channel import token_or_env
    from homer_client.keypoints import KeypointClient
    from PIL import Image

    try:
        rgb = np.asarray(Image.open(args.image).convert("RGB"), dtype=np.uint8)
        frame: dict[str, object] = {"name": args.camera, "rgb": rgb}
        if args.depth is not None:
            if args.intrinsics is None:
                raise ValueError("--depth needs --intrinsics")
            frame["depth"] = np.load(args.depth, allow_pickle=False).astype(np.float32)
            frame["intrinsics"] = _load_intrinsics(args.intrinsics)
            frame["world_from_camera"] = (
                np.load(args.world_from_camera, allow_pickle=False) if args.world_from_camera else np.eye(4)
            )
        segmentation = None
        if args.segmentation is not None:
            segmentation = [np.load(args.segmentation, allow_pickle=False).astype(np.int32)]
        names = {int(k): str(v) for k, v in json.loads(args.segment_names).items()} if args.segment_names else None
    except (OSError, ValueError) as exc:
        print(f"homer keypoints locate: {exc}", file=sys.stderr)
        return 2
    token = token_or_env(args.token)
    try:
        with KeypointClient(args.address, token=token, timeout_s=args.timeout_s, tls_ca_path=args.tls_ca) as client:
            result = client.locate(args.prompt, [frame], args.backend, segmentation, names)
    except ValueError as exc:
        print(f"homer keypoints locate: {exc}", file=sys.stderr)
        return 2
    except grpc.RpcError as exc:
        print(f"homer keypoints locate: {exc.code().name}: {exc.details()}", file=sys.stderr)  # type: ignore[attr-defined]
        return 1
    print(json.dumps(result.to_json()))
    return 0
