"""``homer policy serve``: the keypose and dense policies as one gRPC service.

    homer policy serve --keypose runs/cube/keypose-cond --dense runs/cube/dense
    homer policy serve --policy runs/cube          # runs/cube/keypose and runs/cube/dense

Loads the checkpoints (``homer_policy.checkpoint.load_policy``; a checkpoint of the other
kind is refused with the flag it belongs to), then prints
``serving homer.v1.PolicyService on HOST:PORT`` once it answers health checks (``--port 0``
picks a free port; read it from that line) and stops cleanly on SIGINT/SIGTERM. Without a
dense checkpoint the server answers keypose decisions only (dense ones get
FAILED_PRECONDITION). Concurrent ``Act`` calls of one kind (several robots on one host) share
one forward pass (``--max-batch``, ``--batch-wait-ms``; see :mod:`homer.services.policy.batching`;
``--max-batch 1`` runs them one at a time); a lone robot's calls run alone, without waiting.
On shutdown the
server prints how many forward passes of each size it ran (``batch sizes run: {json}``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

DEFAULT_PORT = 50053
BATCH_SIZES_PREFIX = "batch sizes run: "  # then JSON {kind: {size: forward passes}}, printed on shutdown


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("policy", help="the policy service (keypose + dense sub-policies)")
    sub = parser.add_subparsers(dest="policy_command", metavar="SUBCOMMAND")
    sub.required = True
    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.PolicyService over gRPC",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from homer.services.policy.batching import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH
    from homer.services.policy.sessions import DEFAULT_MAX_SESSIONS
    from homer.services.server import add_server_arguments

    add_server_arguments(serve, default_port=DEFAULT_PORT)
    group = serve.add_argument_group("policies")
    group.add_argument(
        "--keypose", default=None, metavar="CKPT_DIR", help="keypose checkpoint directory (HoMeR or HoMeR-Cond)"
    )
    group.add_argument("--dense", default=None, metavar="CKPT_DIR", help="dense (diffusion) checkpoint directory")
    group.add_argument(
        "--policy",
        default=None,
        metavar="DIR",
        help="DIR/keypose as --keypose and, if it exists, DIR/dense as --dense (explicit flags win)",
    )
    group.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="where the models run; auto = cuda when available (default: %(default)s)",
    )
    group.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    group.add_argument(
        "--max-sessions",
        type=int,
        default=DEFAULT_MAX_SESSIONS,
        help="sessions kept; the least recently used one is dropped beyond this (default: %(default)d)",
    )
    batching = serve.add_argument_group("batching (concurrent Act calls of one kind share a forward pass)")
    batching.add_argument(
        "--max-batch",
        type=int,
        default=DEFAULT_MAX_BATCH,
        help="most requests in one forward pass (default: %(default)d); concurrent sessions' answers then differ "
        "from their answers alone by float rounding only; 1 = one at a time, equal bit for bit; more than "
        "--max-workers cannot fill",
    )
    batching.add_argument(
        "--batch-wait-ms",
        type=float,
        default=DEFAULT_BATCH_WAIT_MS,
        help="longest a request waits for others to join its batch, in [0, 1000] ms (default: %(default)g)",
    )
    serve.set_defaults(func=run_serve)


def checkpoint_paths(args: argparse.Namespace) -> tuple[pathlib.Path, pathlib.Path | None]:
    """(keypose directory, dense directory or None) from ``--keypose``, ``--dense``, ``--policy``."""
    keypose = pathlib.Path(args.keypose) if args.keypose else None
    dense = pathlib.Path(args.dense) if args.dense else None
    if args.policy:
        root = pathlib.Path(args.policy)
        if not root.is_dir():
            raise ValueError(f"--policy: {root} is not a directory (expected {root}/keypose and {root}/dense)")
        keypose = keypose or root / "keypose"
        if dense is None and (root / "dense").exists():
            dense = root / "dense"
    if keypose is None:
        raise ValueError("a keypose checkpoint is required: --keypose CKPT_DIR or --policy DIR (with DIR/keypose)")
    return keypose, dense


def load_checked(path: pathlib.Path, kind: str, flag: str, device: str):  # -> KeyposePolicy | DensePolicy
    """The policy in ``path``; ``CheckpointError`` (a ``ValueError``) unless it is a ``kind`` policy."""
    from homer_policy.checkpoint import CheckpointError, load_policy, read_config

    try:
        found = read_config(path)["policy"]
    except CheckpointError as exc:
        raise CheckpointError(f"{flag}: {exc}") from None
    if found != kind:
        other = "--dense" if found == "dense" else "--keypose"
        raise CheckpointError(
            f"{flag}: {path} holds a {found} policy checkpoint, not a {kind} one (pass it to {other})"
        )
    return load_policy(path, device=device)


def run_serve(args: argparse.Namespace) -> int:
    import torch
    from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server
    from homer.services.server import build_server, serve_until_signalled, server_kwargs_from_args

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        print("homer policy serve: --device cuda, but torch sees no CUDA device (use --device cpu)", file=sys.stderr)
        return 2
    if args.threads < 0:
        print(f"homer policy serve: --threads must be >= 0, got {args.threads}", file=sys.stderr)
        return 2
    if args.max_batch < 1:
        print(f"homer policy serve: --max-batch must be >= 1, got {args.max_batch}", file=sys.stderr)
        return 2
    if not 0.0 <= args.batch_wait_ms <= 1000.0:
        print(f"homer policy serve: --batch-wait-ms must be in [0, 1000], got {args.batch_wait_ms:g}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        keypose_dir, dense_dir = checkpoint_paths(args)
        keypose = load_checked(keypose_dir, "keypose", "--keypose", device)
        dense = load_checked(dense_dir, "dense", "--dense", device) if dense_dir is not None else None
        servicer = PolicyServicer(
            keypose,
            dense,
            str(keypose_dir),
            str(dense_dir or ""),
            args.max_sessions,
            max_batch=args.max_batch,
            batch_wait_s=args.batch_wait_ms / 1e3,
        )
        running = build_server([add_to_server(servicer)], [SERVICE_NAME], **server_kwargs_from_args(args))
    except (ValueError, OSError, RuntimeError) as exc:  # RuntimeError: torch refusing the weights
        print(f"homer policy serve: {exc}", file=sys.stderr)
        return 2
    cond = "HoMeR-Cond" if keypose.config.conditioned else "HoMeR"
    dense_text = (
        f"dense {dense_dir} (cameras {', '.join(dense.config.cameras)})" if dense is not None else "no dense policy"
    )
    batching = (
        f"batches of up to {args.max_batch}, {args.batch_wait_ms:g} ms wait" if args.max_batch > 1 else "one at a time"
    )
    print(
        f"policies on {device}: keypose {keypose_dir} ({cond}, {keypose.config.num_points} points); {dense_text}; "
        f"{batching}; {torch.get_num_threads()} torch threads",
        flush=True,
    )
    code = serve_until_signalled(running)
    servicer.close()
    sizes = {kind: batcher.batch_sizes() for kind, batcher in servicer.batchers.items()}
    print(f"{BATCH_SIZES_PREFIX}{json.dumps(sizes, sort_keys=True)}", flush=True)
    return code
