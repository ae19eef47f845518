"""``homer breakdown``: where episodes fail, by the target object's shape and pose.

Merges the episodes of ``results.json`` / ``generalization.json`` / ``paper.json`` files of one (task, policy) and
counts episodes and successes per bin (``[low, high)``, the last closed) of each factor.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option

_LOGGER = logging.getLogger(__name__)
ROBOT_START_XY = (0.0, 0.0)  # the simulator resets the base to the world origin, yaw 0 (RETRACT_Q)

BINS: dict[str, tuple[float, ...]] = {
    "long_side_cm": (4.0, 5.5, 7.0, 8.0),
    "width_cm": (2.0, 3.0, 4.0, 5.5),
    "height_cm": (2.0, 3.0, 4.0, 5.0, 5.5),
    "long_axis_to_closing_deg": (0.0, 30.0, 60.0, 90.0),
    "dense_start_offset_cm": (0.0, 1.0, 2.0, 3.0, 4.0, 10.0),
}


@dataclass(frozen=True)
class Episode:
    """One episode's outcome and the factors it could be measured on (None where it cannot)."""

    seed: int
    success: bool
    factors: dict[str, float | None]
    regrasps: int | None = None


def _wrap_half_turn(angle_rad: float) -> float:
    """``angle_rad`` folded into [0, pi/2]: the angle between two undirected lines."""
    folded = abs(math.remainder(angle_rad, math.pi))
    return min(folded, math.pi - folded)


def target_object(scene: dict[str, Any]) -> dict[str, Any] | None:
    """The scene's object named by ``target_body`` (or its only object), if it is a box."""
    objects = scene.get("objects") or []
    target = next((o for o in objects if o.get("body") == scene.get("target_body")), None)
    if target is None and len(objects) == 1:
        target = objects[0]
    return target if target is not None and target.get("shape") == "box" else None


def long_axis_to_closing_rad(size: list[float], xy: list[float], yaw_rad: float) -> float | None:
    """Angle in [0, pi/2] between a box's long horizontal axis and the nominal closing axis.

    The nominal closing axis is horizontal and perpendicular to the reach from the robot's start
    to the box: the scripted expert's pre-grasp closes along it (give or take 15 degrees) and turns
    to the nearest pair of faces, which is what a policy learns from cube demonstrations; so near 0
    a cube-trained policy closes across the long side, near pi/2 across the narrow one. The box's local x lies at ``yaw_rad`` in the world's horizontal plane, its local y at
    ``yaw_rad + pi/2``; the long one has the larger half-extent. The nominal closing axis is at
    ``atan2(y - y0, x - x0) + pi/2`` with ``(x0, y0)`` the robot's start. None for a box that is
    square in plan (every horizontal face pair is the same).
    """
    hx, hy = float(size[0]), float(size[1])
    if math.isclose(hx, hy, rel_tol=0.0, abs_tol=1e-9):
        return None
    long_axis_rad = yaw_rad if hx > hy else yaw_rad + math.pi / 2
    reach_rad = math.atan2(xy[1] - ROBOT_START_XY[1], xy[0] - ROBOT_START_XY[0])
    return _wrap_half_turn(long_axis_rad - (reach_rad + math.pi / 2))


def episode_factors(result: dict[str, Any]) -> dict[str, float | None]:
    """The factors of one episode record (an ``EpisodeResult`` as JSON).

    ``long_side_cm``, ``width_cm``, ``height_cm``: the target box's horizontal extents and height
    (``2 x`` MuJoCo's half-extents); ``long_axis_to_closing_deg`` (boxes not square in plan):
    :func:`long_axis_to_closing_rad` in degrees; ``dense_start_offset_cm``: the horizontal distance
    from the end effector to the target when the agent first acted in dense mode (None if never).
    """
    factors: dict[str, float | None] = dict.fromkeys(BINS)
    offset_m = result.get("dense_start_offset_m")
    if offset_m is not None:
        factors["dense_start_offset_cm"] = 100.0 * float(offset_m)
    box = target_object(result.get("scene") or {})
    if box is not None:
        hx, hy, hz = (float(h) for h in box["size"][:3])
        factors["long_side_cm"] = 200.0 * max(hx, hy)
        factors["width_cm"] = 200.0 * min(hx, hy)
        factors["height_cm"] = 200.0 * hz
        angle_rad = long_axis_to_closing_rad(box["size"], box["xy"], float(box["yaw_rad"]))
        factors["long_axis_to_closing_deg"] = None if angle_rad is None else math.degrees(angle_rad)
    return factors


def load_groups(paths: Sequence[str | Path]) -> dict[tuple[str, str], list[Episode]]:
    """(task, policy label) -> its episodes, from ``results.json``, ``generalization.json`` and ``paper.json`` files.

    An episode seen twice for one group (the same seed in two files) is an error: merging
    overlapping runs would count it twice.
    """
    groups: dict[tuple[str, str], dict[int, Episode]] = {}
    for path in paths:
        for task, label, results in _summaries(Path(path)):
            group = groups.setdefault((task, label), {})
            for record in results:
                seed = int(record["seed"])
                if seed in group:
                    raise ValueError(f"{path}: seed {seed} of {label} on {task} is already in an earlier file")
                regrasps = record.get("regrasps")
                group[seed] = Episode(
                    seed, bool(record["success"]), episode_factors(record), None if regrasps is None else int(regrasps)
                )
    return {key: [episodes[s] for s in sorted(episodes)] for key, episodes in groups.items()}


def _summaries(path: Path) -> list[tuple[str, str, list[dict[str, Any]]]]:
    try:
        document = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if isinstance(document, list):  # homer eval's results.json: a list of summaries
        summaries = [(s.get("task"), s.get("label"), s.get("results")) for s in document if isinstance(s, dict)]
    elif isinstance(document, dict) and isinstance(document.get("cells"), dict):  # the benchmarks'
        summaries = [(c.get("task"), _cell_label(c), c.get("results")) for c in document["cells"].values()]
    else:
        summaries = []
    if not summaries or any(not isinstance(r, list) or task is None or label is None for task, label, r in summaries):
        raise ValueError(
            f"{path}: neither homer eval's results.json nor homer benchmark's generalization.json or paper.json"
        )
    return summaries


def _cell_label(cell: dict[str, Any]) -> str | None:
    """A benchmark cell's policy: its table row (``paper.json``: ``homer_no_retries`` beside
    ``homer``) or method, and its training seed where it has one (the seeds stay apart)."""
    name = cell.get("row", cell.get("method"))
    if name is None or "seed" not in cell:
        return name
    return f"{name}, training seed {cell['seed']}"


def count_bins(episodes: list[Episode], factor: str, edges: tuple[float, ...]) -> list[dict[str, Any]]:
    """Episodes and successes per ``[edges[i], edges[i+1])`` bin of ``factor`` (last bin closed)."""
    bins = []
    for i, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == len(edges) - 2

        def inside(value: float | None, low: float = low, high: float = high, last: bool = last) -> bool:
            return value is not None and low <= value and (value < high or (last and value <= high))

        chosen = [e for e in episodes if inside(e.factors[factor])]
        bins.append({"bin": [low, high], "episodes": len(chosen), "successes": sum(e.success for e in chosen)})
    return bins


def breakdown(groups: dict[tuple[str, str], list[Episode]]) -> dict[str, Any]:
    """The JSON document ``homer breakdown`` prints."""
    out = []
    for (task, label), episodes in groups.items():
        factors = {}
        for factor, edges in BINS.items():
            measured = [e for e in episodes if e.factors[factor] is not None]
            if not measured:
                continue
            outside = [e.seed for e in measured if not edges[0] <= e.factors[factor] <= edges[-1]]
            factors[factor] = {"bins": count_bins(measured, factor, edges), "outside_bins": len(outside)}
        counted = sorted({e.regrasps for e in episodes if e.regrasps is not None})
        out.append(
            {
                "task": task,
                "policy": label,
                "episodes": len(episodes),
                "successes": sum(e.success for e in episodes),
                "seeds": _seed_ranges([e.seed for e in episodes]),
                "factors": factors,
                "regrasps": [
                    {
                        "regrasps": k,
                        "episodes": sum(e.regrasps == k for e in episodes),
                        "successes": sum(e.success and e.regrasps == k for e in episodes),
                    }
                    for k in counted
                ],
                "failures": [
                    {"seed": e.seed, **{k: round(v, 2) for k, v in e.factors.items() if v is not None}}
                    for e in episodes
                    if not e.success
                ],
            }
        )
    return {"groups": out}


def _seed_ranges(seeds: list[int]) -> list[list[int]]:
    """Sorted seeds as inclusive ``[first, last]`` runs."""
    runs: list[list[int]] = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][1] + 1:
            runs[-1][1] = seed
        else:
            runs.append([seed, seed])
    return runs


def plot(document: dict[str, Any], path: str | Path) -> Path:
    """Success rate per bin, one panel per factor, one bar per (task, policy) group; n above each bar."""
    import matplotlib  # only --plot needs it; it costs every ``homer`` command about 0.3 s to import

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = document["groups"]
    factors = [f for f in BINS if any(f in g["factors"] for g in groups)]
    if not factors:
        raise ValueError("nothing to plot: no episode has a box target or a dense hand-off")
    fig, axes = plt.subplots(1, len(factors), figsize=(3.2 * len(factors), 3.2), squeeze=False, sharey=True)
    width = 0.8 / max(1, len(groups))
    for ax, factor in zip(axes[0], factors):
        edges = BINS[factor]
        labels = [f"{lo:g}–{hi:g}" for lo, hi in zip(edges[:-1], edges[1:])]
        for j, group in enumerate(groups):
            bins = group["factors"].get(factor, {}).get("bins")
            if not bins:
                continue
            xs = [i + (j - (len(groups) - 1) / 2) * width for i in range(len(bins))]
            rates = [b["successes"] / b["episodes"] if b["episodes"] else 0.0 for b in bins]
            ax.bar(xs, rates, width, label=f"{group['policy']} on {group['task']}")
            for x, rate, b in zip(xs, rates, bins):
                ax.text(x, rate + 0.02, f"{b['successes']}/{b['episodes']}", ha="center", fontsize=6)
        ax.set_xticks(range(len(labels)), labels, fontsize=7)
        ax.set_xlabel(factor)
        ax.set_ylim(0, 1.12)
    axes[0][0].set_ylabel("success rate")
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


@dataclass(frozen=True)
class BreakdownConfig:
    """Which results ``homer breakdown`` reads, and what it writes."""

    results: tuple[Path, ...] = field(metadata=option(positional=True, metavar="RESULTS"))
    """results.json (homer eval), generalization.json or paper.json (homer benchmark) files"""
    plot: Path | None = field(default=None, metadata=option(metavar="PNG"))
    """write the success rates per bin as a PNG here"""
    compact: bool = False
    """print the JSON on one line"""


def run(config: BreakdownConfig) -> int:
    """Print the breakdown of ``config.results`` (and plot it); 2 on unreadable input."""
    try:
        document = breakdown(load_groups(config.results))
        if config.plot:
            plot(document, config.plot)
    except ValueError as exc:
        print(f"homer breakdown: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(document, indent=None if config.compact else 2))
    if config.plot:
        _LOGGER.info("homer breakdown: wrote %s", config.plot)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "breakdown",
        help="success per bin of the target's shape, pose and hand-off distance, from evaluation results",
        description="Count successes per bin of the target box's size and yaw, of the keypose hand-off distance "
        "and of the retried grasps, from evaluation results; prints JSON (docs/evaluation.md).",
        usage="%(prog)s RESULTS [RESULTS ...] [--plot PNG] [--compact]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, BreakdownConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(BreakdownConfig, args)))
