"""``homer info``: summarise a dataset (format, cameras, episodes, steps, tasks, modes, keyposes).

Reads only attrs and the per-step mode labels, never images, so it is quick on large stores.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from homer_client.vocabulary import NUM_POLICY_MODES, POLICY_MODE_NAMES

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.store import Dataset, open_dataset


@dataclass(frozen=True)
class InfoConfig:
    """Which dataset ``homer info`` summarises, and in which form."""

    dataset: Path = field(metadata=option(positional=True, metavar="DATASET"))
    """path of the dataset (a HoMeR zarr store directory)"""
    json: bool = False
    """print one JSON object instead of text"""


def summarize(dataset: Dataset) -> dict[str, Any]:
    """The summary as a JSON-able dict.

    ``success_share`` is over the episodes whose success was recorded (``None`` if none was);
    ``mode_shares`` are fractions of all steps; ``keyposes_per_episode`` has mean/min/max.
    """
    meta = dataset.meta
    steps: list[int] = []
    keyposes: list[int] = []
    tasks: Counter[str] = Counter()
    successes: list[bool] = []
    mode_counts = np.zeros(NUM_POLICY_MODES, dtype=np.int64)
    seeds: Counter[tuple[str, int]] = Counter()
    for episode in dataset:
        seeds[(episode.task, episode.seed)] += 1
        steps.append(episode.num_steps)
        keyposes.append(int(episode.attrs["num_keyposes"]))
        tasks[episode.task] += 1
        if episode.success is not None:
            successes.append(bool(episode.success))
        mode_counts += np.bincount(episode.modes().astype(np.int64), minlength=NUM_POLICY_MODES)
    total = int(sum(steps))
    return {
        "path": str(dataset.path),
        "format_version": meta.format_version,
        "cameras": list(meta.cameras),
        "image_size": list(meta.image_size),
        "control_hz": meta.control_hz,
        "num_points": meta.num_points,
        "episodes": len(dataset),
        "steps_total": total,
        "steps_mean": total / len(steps) if steps else 0.0,
        "tasks": dict(sorted(tasks.items())),
        "success_share": sum(successes) / len(successes) if successes else None,
        "success_recorded": len(successes),
        "mode_shares": {m: (int(c) / total if total else 0.0) for m, c in zip(POLICY_MODE_NAMES, mode_counts)},
        "keyposes_per_episode": {
            "mean": float(np.mean(keyposes)) if keyposes else 0.0,
            "min": int(min(keyposes)) if keyposes else 0,
            "max": int(max(keyposes)) if keyposes else 0,
        },
        # {task: [seed, ...]} of seeds recorded more than once (an episode counted twice in training)
        "repeated_seeds": {
            task: sorted(seed for (t, seed), n in seeds.items() if t == task and n > 1)
            for task in sorted({t for (t, _), n in seeds.items() if n > 1})
        },
        "metadata": meta.metadata,
    }


def format_summary(summary: dict[str, Any]) -> str:
    """The human-readable form of ``summarize``'s dict."""
    h, w = summary["image_size"]
    success = summary["success_share"]
    kp = summary["keyposes_per_episode"]
    lines = [
        f"dataset         {summary['path']}",
        f"format_version  {summary['format_version']}",
        f"cameras         {', '.join(summary['cameras'])}",
        f"image_size      {h}x{w} (HxW)",
        f"control_hz      {summary['control_hz']:g}",
        f"num_points      {summary['num_points']}",
        f"episodes        {summary['episodes']}",
        f"steps           {summary['steps_total']} total, {summary['steps_mean']:.1f} mean per episode",
        "tasks           " + (", ".join(f"{t}: {n}" for t, n in summary["tasks"].items()) or "-"),
        "success         "
        + (f"{success:.1%} of {summary['success_recorded']} recorded" if success is not None else "not recorded"),
        "modes           " + ", ".join(f"{m} {s:.1%}" for m, s in summary["mode_shares"].items()),
        f"keyposes        {kp['mean']:.2f} mean per episode (min {kp['min']}, max {kp['max']})",
    ]
    for task, seeds in summary["repeated_seeds"].items():
        lines.append(f"WARNING         {task}: seeds recorded more than once: {', '.join(map(str, seeds))}")
    return "\n".join(lines)


def info(config: InfoConfig) -> int:
    """Print the summary of ``config.dataset``; 2 if it is not a dataset."""
    try:
        summary = summarize(open_dataset(config.dataset))
    except (FileNotFoundError, ValueError) as exc:  # DatasetError is a ValueError
        print(f"homer info: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary) if config.json else format_summary(summary))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "info",
        help="summarise a recorded dataset",
        description="Summarise a dataset: format, cameras, episodes, steps, tasks, modes, keyposes and any seed "
        "recorded twice. Reads no images.",
        usage="%(prog)s DATASET [--json]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, InfoConfig)
    parser.set_defaults(func=lambda args: info(config_from_args(InfoConfig, args)))
