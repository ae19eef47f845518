"""What ``homer eval`` runs (:class:`EvalConfig`, from which its options are derived), and the
checks that turn it into checkpoint folders and a worker count."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from homer.clients.evaluation.handoff import Handoff
from homer.clients.evaluation.workers import worker_count
from homer.clients.remote import RemoteConfig
from homer.clients.sim.tasks import TASK_NAMES

from homer.config_cli import add_config_arguments, config_from_args, option
from homer_policy.agent import AgentConfig

SalientSource = Literal["auto", "none", "oracle", "keypoints"]


def _task_name(text: str) -> str:
    if text not in TASK_NAMES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(TASK_NAMES)}, got {text!r}")
    return text


@dataclass(frozen=True)
class EvalConfig:
    """What ``homer eval`` runs: episodes, checkpoints, salient points, the agent, the services."""

    task: str = field(metadata=option(parse=_task_name, metavar="TASK"))
    """simulated task: cube, cube_size, cube_distractor, cube_specified, ..."""
    target: str | None = field(default=None, metadata=option(metavar="COLOUR"))
    """cube_specified: the cube the episode names (green, red)"""
    episodes: int = field(default=20, metadata=option(metavar="N"))
    """number of episodes"""
    seed_start: int | None = field(default=None, metadata=option(metavar="SEED"))
    """first seed (default: the held-out range, 100000)"""
    max_steps: int | None = field(default=None, metadata=option(metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    image_size: int = field(default=128, metadata=option(metavar="PX"))
    """camera image side in pixels"""
    policy: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """run folder holding keypose/ and dense/ checkpoints"""
    keypose: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """keypose checkpoint folder (overrides --policy)"""
    dense: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """dense checkpoint folder (overrides --policy)"""
    dense_only: bool = False
    """the DP (WBC) baseline: the dense policy alone"""
    handoff: Handoff = field(default="policy", metadata=option(metavar="WHO"))
    """policy or expert: who brings the arm to dense mode"""
    execute_steps: int | None = field(default=None, metadata=option(metavar="N"))
    """dense actions per chunk (default: the checkpoint's; in-process)"""
    inference_samples: int | None = field(default=None, metadata=option(metavar="N"))
    """DDIM samples per dense chunk (default: the checkpoint's; in-process)"""
    salient_point: SalientSource = field(default="auto", metadata=option(metavar="SOURCE"))
    """keypoints, oracle or none; auto: keypoints for Cond"""
    keypoint_backend: str = field(default="color", metadata=option(metavar="NAME"))
    """in-process keypoint backend"""
    prompt: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """object prompt for the keypoints (default: the task's)"""
    video_dir: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """write an MP4 per episode into this folder"""
    video_episodes: int = field(default=1_000_000, metadata=option(metavar="N"))
    """only the first N episodes get videos"""
    out: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """folder for results.json"""
    label: str | None = field(default=None, metadata=option(metavar="TEXT"))
    """name of the policy in the table"""
    keep_going: bool = False
    """count a crashing episode as a failure and go on"""
    json: bool = False
    """print the summary as JSON instead of a table"""
    workers: int = field(default=0, metadata=option(metavar="N"))
    """episode processes (--ray: actors); 0: all cores"""
    ray: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """run the episodes on the Ray cluster at HOST:PORT (in-process only)"""
    agent: AgentConfig = field(default_factory=AgentConfig)
    remote: RemoteConfig = field(default_factory=RemoteConfig)


def parse_config(argv: Sequence[str]) -> EvalConfig:
    """The config ``homer eval <argv>`` runs (bad flags exit as the command does)."""
    parser = argparse.ArgumentParser(prog="homer eval")
    add_config_arguments(parser, EvalConfig)
    return config_from_args(EvalConfig, parser.parse_args(list(argv)))


LOCAL_CHECKPOINT_FLAGS = (("--policy", "policy"), ("--keypose", "keypose"), ("--dense", "dense"))


def resolve_checkpoints(config: EvalConfig) -> tuple[str | None, str | None]:
    """(keypose dir, dense dir) from ``--policy DIR`` (DIR/keypose, DIR/dense) and the explicit flags.

    With ``--remote`` there are none: the policy server's checkpoints decide, and what the
    robot side needs of them (conditioned or not, cameras, execute steps) comes from its
    ``GetInfo``; a local checkpoint flag is refused rather than silently ignored.
    """
    if config.remote.remote:
        given = [flag for flag, name in LOCAL_CHECKPOINT_FLAGS if getattr(config, name) is not None]
        if given:
            raise ValueError(
                f"{', '.join(given)}: with --remote the policy server's checkpoints decide "
                "(homer policy serve --keypose/--dense); drop the local checkpoint flags"
            )
        return None, None
    keypose = str(config.keypose) if config.keypose is not None else None
    dense = str(config.dense) if config.dense is not None else None
    if config.policy is not None:
        root = Path(config.policy)
        keypose = keypose or (str(root / "keypose") if (root / "keypose").is_dir() else None)
        dense = dense or (str(root / "dense") if (root / "dense").is_dir() else None)
    if config.dense_only:
        if dense is None:
            raise ValueError("--dense-only needs a dense checkpoint (--dense DIR, or --policy DIR with DIR/dense)")
        return None, dense
    if keypose is None:
        raise ValueError(
            "no keypose checkpoint: pass --policy DIR (with DIR/keypose) or --keypose DIR, or --dense-only"
        )
    return keypose, dense


def resolve_workers(config: EvalConfig) -> int:
    """The processes ``config``'s episodes run on: ``--workers`` (0: the cores available), at most
    one per episode; one with ``--remote``, whose episodes run one after another. With ``--ray``
    the Ray actors asked for, as given (0: the cluster's CPUs, known once connected)."""
    if config.workers < 0:
        raise ValueError(f"--workers {config.workers}: expected a whole number >= 0 (0: the cores available)")
    if config.remote.remote:
        if config.ray is not None:
            raise ValueError("--ray: in-process only; with --remote the services run the policies")
        if config.workers > 1:
            raise ValueError("--workers: in-process only; with --remote the episodes run one after another")
        return 1
    if config.ray is not None:
        if config.video_dir is not None:
            raise ValueError("--video-dir: not with --ray, whose episodes run on the cluster's machines")
        return config.workers
    return worker_count(config.workers, config.episodes)


def task_label(config: EvalConfig) -> str:
    """The task's name in the summary (with its target cube, if named)."""
    return config.task + (f"[{config.target}]" if config.target else "")
