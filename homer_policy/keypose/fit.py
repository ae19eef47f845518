"""``homer fit``: how far a keypose policy's decisions land from a dataset's keypose labels.

For each keypose segment of the chosen episodes the policy decides once, from the observation at
the segment's first step (its point cloud and proprioception, and for HoMeR-Cond the segment's
salient point), and is compared with the segment's labels: the position error
``|p_pred - p_label|`` (m, world), the rotation error ``angle(R_label^T R_pred)`` (degrees), and
whether the gripper command and the next mode agree. Rows are grouped by the keypose's index in
its episode (0: the first keypose, the base keypose of a base + arm demonstration), where the
demonstrations' keyposes of one index are the same step of the task. On the training episodes
this is the policy's fit; on other demonstrations of the task, how it generalises.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from homer_client.geometry import quat_angle_between

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.checkpoint import load_policy, read_config
from homer_policy.data.readers import KeyposeSamples
from homer_policy.train.cli import parse_episodes


@dataclass(frozen=True)
class FitConfig:
    """Which keypose policy ``homer fit`` checks, against which demonstrations."""

    keypose: Path = field(metadata=option(positional=True, metavar="KEYPOSE_DIR"))
    """keypose checkpoint folder"""
    data: Path = field(metadata=option(metavar="DIR"))
    """dataset store with keypose annotations"""
    episodes: tuple[int, ...] | None = field(default=None, metadata=option(parse=parse_episodes, metavar="LIST"))
    """episodes to check, e.g. '0-19' (default: all)"""


def _summary(values: list[float], digits: int) -> dict[str, float]:
    return {
        "median": round(float(np.median(values)), digits),
        "mean": round(float(np.mean(values)), digits),
        "max": round(float(np.max(values)), digits),
    }


def fit_report(config: FitConfig) -> dict[str, Any]:
    """The JSON-able report: per keypose index, the count, position and rotation errors, and the
    gripper and next-mode agreement; ``all``: the same over every segment."""
    kind = read_config(config.keypose)["policy"]
    if kind != "keypose":
        raise ValueError(f"{config.keypose} is a {kind} checkpoint, not a keypose one")
    policy = load_policy(config.keypose)
    samples = KeyposeSamples(
        config.data, episodes=None if config.episodes is None else list(config.episodes), temporal_augmentation=0.0
    )
    rows: dict[int, list[tuple[float, float, bool, bool]]] = {}
    for i in range(len(samples)):
        index = samples.keypose_row(i)
        sample = samples[i]
        salient = sample["salient_point"] if policy.config.conditioned else None
        pred = policy.predict(sample["point_cloud"], sample["proprio"], salient)
        position_m = float(np.linalg.norm(np.asarray(pred.position, np.float64) - sample["target_position"]))
        rotation_deg = math.degrees(quat_angle_between(pred.quaternion, sample["target_quaternion"]))
        gripper_ok = (float(pred.gripper) > 0.5) == (float(sample["target_gripper"]) > 0.5)
        mode_ok = int(pred.next_mode) == int(sample["next_mode"])
        rows.setdefault(int(index), []).append((position_m, rotation_deg, gripper_ok, mode_ok))

    def group(entries: list[tuple[float, float, bool, bool]]) -> dict[str, Any]:
        return {
            "segments": len(entries),
            "position_error_m": _summary([e[0] for e in entries], 4),
            "rotation_error_deg": _summary([e[1] for e in entries], 2),
            "gripper_agrees": round(float(np.mean([e[2] for e in entries])), 3),
            "next_mode_agrees": round(float(np.mean([e[3] for e in entries])), 3),
        }

    every = [entry for entries in rows.values() for entry in entries]
    if not every:
        raise ValueError(f"{config.data}: the chosen episodes have no keypose segments")
    return {
        "keypose": str(config.keypose),
        "data": str(config.data),
        "episodes": len(samples.episode_indices),
        "by_keypose": {str(k): group(v) for k, v in sorted(rows.items())},
        "all": group(every),
    }


def fit(config: FitConfig) -> int:
    try:
        report = fit_report(config)
    except (ValueError, FileNotFoundError) as exc:
        print(f"homer fit: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="how far a keypose policy's decisions land from a dataset's keypose labels",
        description="Decide once per keypose segment of the demonstrations and print, per keypose index, the "
        "position and rotation errors and the gripper and next-mode agreement (JSON).",
        usage="%(prog)s KEYPOSE_DIR --data DIR [--episodes LIST]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, FitConfig)
    parser.set_defaults(func=lambda args: fit(config_from_args(FitConfig, args)))
