"""``homer policy serve``: the keypose and dense policies as one gRPC service.

    homer policy serve --keypose runs/cube/keypose-cond --dense runs/cube/dense
    homer policy serve --policy runs/cube          # runs/cube/keypose and runs/cube/dense

On shutdown it prints ``batch sizes run: {json}`` (forward passes of each size, per kind) to stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import pathlib
import sys
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from homer.services.policy.batching import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH
from homer.services.policy.sessions import DEFAULT_MAX_SESSIONS
from homer.services.server import ServerConfig, configure_logging, serve_until_signalled, start_server

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.checkpoint import CheckpointError, load_policy, read_config

if TYPE_CHECKING:
    from homer_policy.dense.policy import DensePolicy
    from homer_policy.keypose.policy import KeyposePolicy

_LOGGER = logging.getLogger(__name__)

DEFAULT_PORT = 50053
BATCH_SIZES_PREFIX = "batch sizes run: "  # then JSON {kind: {size: forward passes}}, printed on shutdown


@dataclass(frozen=True)
class BatchingConfig:
    """batching (concurrent Act calls of one kind share a forward pass)"""

    max_batch: int = field(default=DEFAULT_MAX_BATCH, metadata=option(metavar="N"))
    """most requests in one forward pass; 1 = one at a time"""
    batch_wait_ms: float = field(default=DEFAULT_BATCH_WAIT_MS, metadata=option(metavar="MS"))
    """longest a request waits for batch-mates, 0 to 1000 ms"""


@dataclass(frozen=True)
class PolicyServeConfig:
    """``homer policy serve``: the checkpoints, where they run, batching and the server."""

    keypose: pathlib.Path | None = field(default=None, metadata=option(metavar="CKPT_DIR"))
    """keypose checkpoint directory (HoMeR or HoMeR-Cond)"""
    dense: pathlib.Path | None = field(default=None, metadata=option(metavar="CKPT_DIR"))
    """dense (diffusion) checkpoint directory"""
    policy: pathlib.Path | None = field(default=None, metadata=option(metavar="DIR"))
    """DIR/keypose and, if there, DIR/dense (explicit flags win)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """where the models run; auto = cuda if available"""
    threads: int = field(default=0, metadata=option(metavar="N"))
    """torch CPU threads; 0 = torch's default"""
    max_sessions: int = field(default=DEFAULT_MAX_SESSIONS, metadata=option(metavar="N"))
    """sessions kept; then the least recently used one goes"""
    batching: BatchingConfig = field(default_factory=BatchingConfig)
    server: ServerConfig = field(default_factory=lambda: ServerConfig(port=DEFAULT_PORT))


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """``homer policy serve``."""
    serve = sub.add_parser(
        "serve",
        help="serve homer.v1.PolicyService over gRPC",
        description="Serve the keypose and dense policies; prints 'serving ... on HOST:PORT' once healthy.",
        usage="%(prog)s (--policy DIR | --keypose CKPT_DIR [--dense CKPT_DIR]) [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(serve, PolicyServeConfig)
    serve.set_defaults(func=lambda args: run_serve(config_from_args(PolicyServeConfig, args)))


def checkpoint_paths(config: PolicyServeConfig) -> tuple[pathlib.Path, pathlib.Path | None]:
    """(keypose directory, dense directory or None) from ``--keypose``, ``--dense``, ``--policy``."""
    keypose, dense = config.keypose, config.dense
    if config.policy:
        root = config.policy
        if not root.is_dir():
            raise ValueError(f"--policy: {root} is not a directory (expected {root}/keypose and {root}/dense)")
        keypose = keypose or root / "keypose"
        if dense is None and (root / "dense").exists():
            dense = root / "dense"
    if keypose is None:
        raise ValueError("a keypose checkpoint is required: --keypose CKPT_DIR or --policy DIR (with DIR/keypose)")
    return keypose, dense


def load_checked(path: pathlib.Path, kind: str, flag: str, device: str) -> KeyposePolicy | DensePolicy:
    """The policy in ``path``; ``CheckpointError`` (a ``ValueError``) unless it is a ``kind`` policy."""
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


def _refusal(config: PolicyServeConfig, cuda: bool) -> str:
    """Why the settings cannot run here ("" when they can)."""
    batching = config.batching
    if config.device == "cuda" and not cuda:
        return "--device cuda, but torch sees no CUDA device (use --device cpu)"
    if config.threads < 0:
        return f"--threads must be >= 0, got {config.threads}"
    if batching.max_batch < 1:
        return f"--max-batch must be >= 1, got {batching.max_batch}"
    if not 0.0 <= batching.batch_wait_ms <= 1000.0:
        return f"--batch-wait-ms must be in [0, 1000], got {batching.batch_wait_ms:g}"
    return ""


def run_serve(config: PolicyServeConfig) -> int:
    """Serve until SIGINT/SIGTERM; 2 when the settings, the checkpoints or the port are refused."""
    # torch (imported by the policy server too) stays out of `homer --help` and the light commands.
    import torch
    from homer.services.policy.server import SERVICE_NAME, PolicyServicer, add_to_server

    configure_logging(config.server.log_level)
    problem = _refusal(config, torch.cuda.is_available())
    if problem:
        print(f"homer policy serve: {problem}", file=sys.stderr)
        return 2
    device = config.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if config.threads:
        torch.set_num_threads(config.threads)
    batching = config.batching
    try:
        keypose_dir, dense_dir = checkpoint_paths(config)
        keypose = load_checked(keypose_dir, "keypose", "--keypose", device)
        dense = load_checked(dense_dir, "dense", "--dense", device) if dense_dir is not None else None
        servicer = PolicyServicer(
            keypose,
            dense,
            keypose_checkpoint=str(keypose_dir),
            dense_checkpoint=str(dense_dir or ""),
            max_sessions=config.max_sessions,
            max_batch=batching.max_batch,
            batch_wait_s=batching.batch_wait_ms / 1e3,
        )
        running = start_server([add_to_server(servicer)], [SERVICE_NAME], config.server)
    except (ValueError, OSError, RuntimeError) as exc:  # RuntimeError: torch refusing the weights
        print(f"homer policy serve: {exc}", file=sys.stderr)
        return 2
    cond = "HoMeR-Cond" if keypose.config.conditioned else "HoMeR"
    dense_text = (
        f"dense {dense_dir} (cameras {', '.join(dense.config.cameras)})" if dense is not None else "no dense policy"
    )
    batch_text = (
        f"batches of up to {batching.max_batch}, {batching.batch_wait_ms:g} ms wait"
        if batching.max_batch > 1
        else "one at a time"
    )
    _LOGGER.info(
        "policies on %s: keypose %s (%s, %d points); %s; %s; %d torch threads",
        device,
        keypose_dir,
        cond,
        keypose.config.num_points,
        dense_text,
        batch_text,
        torch.get_num_threads(),
    )
    code = serve_until_signalled(running)
    servicer.close()
    sizes = {kind: batcher.batch_sizes() for kind, batcher in servicer.batchers.items()}
    # stdout, not the log: clients/bench/loadtest.py reads this line
    print(f"{BATCH_SIZES_PREFIX}{json.dumps(sizes, sort_keys=True)}", flush=True)
    return code
