"""``homer bench evaluation``: what ``--workers`` and ``--ray`` save on one evaluation's wall time.

The same episodes run serially in-process (at the workers' one torch thread, so that the episodes
can be compared), on ``--workers`` processes, and on the actors of a Ray cluster (``--ray ADDRESS``,
or a loopback head started here with ``--workers`` CPUs). Prints one JSON object: each run's wall
seconds and successes, whether its per-episode results equal the serial run's, and provenance.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig
from homer.clients.evaluation.on_ray import local_cluster
from homer.clients.evaluation.results import EpisodeResult
from homer.clients.evaluation.workers import WORKER_TORCH_THREADS
from homer.clients.software import cpu_cores, cpu_model, software_versions

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option, whole_number
from homer_policy.pretrained import DEFAULT_POLICY_DIR

_positive = whole_number(1)


@dataclass(frozen=True)
class EvaluationBenchConfig:
    """What ``homer bench evaluation`` times."""

    task: str = field(default="cube", metadata=option(metavar="TASK"))
    """simulated task"""
    episodes: int = field(default=10, metadata=option(parse=_positive, metavar="N"))
    """episodes of every run"""
    policy: Path = field(default=DEFAULT_POLICY_DIR, metadata=option(metavar="DIR"))
    """run folder holding keypose/ and dense/ (default: the shipped cube_cond_cpu)"""
    max_steps: int | None = field(default=None, metadata=option(parse=_positive, metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    workers: int = field(default=2, metadata=option(parse=whole_number(2), metavar="N"))
    """worker processes, and the CPUs of the Ray head started here"""
    ray: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """time this Ray cluster instead of a loopback head started here"""
    skip_ray: bool = False
    """time serial and --workers only"""


def eval_config(config: EvaluationBenchConfig, **where: Any) -> EvalConfig:
    """The evaluation every run makes, on ``where`` (``workers=...``, ``ray=...``)."""
    return EvalConfig(
        task=config.task, episodes=config.episodes, max_steps=config.max_steps, policy=config.policy, **where
    )


def episode_record(result: EpisodeResult) -> dict[str, Any]:
    """What an episode did: its result but the wall time (which is what differs between runs)."""
    return {k: v for k, v in dataclasses.asdict(result).items() if k != "wall_s"}


def timed(run: Callable[[], list[Any]]) -> tuple[float, Any]:
    """``(wall seconds, the summary)`` of one evaluation."""
    started = time.perf_counter()
    (summary,) = run()
    return time.perf_counter() - started, summary


def section(wall_s: float, summary: Any, reference: list[dict[str, Any]] | None) -> dict[str, Any]:
    """One run's line of the report."""
    records = [episode_record(r) for r in summary.results]
    out: dict[str, Any] = {"wall_s": round(wall_s, 2), "successes": summary.successes, "episodes": summary.episodes}
    if reference is not None:
        out["identical_to_serial"] = records == reference
    return out


def serial_at_one_thread(config: EvaluationBenchConfig) -> tuple[float, Any]:
    """The serial run, at the workers' torch thread count (the serial default would round otherwise)."""
    import torch  # the policy extra, as for every evaluation

    before = torch.get_num_threads()
    torch.set_num_threads(WORKER_TORCH_THREADS)
    try:
        return timed(lambda: evaluate(eval_config(config, workers=1)))
    finally:
        torch.set_num_threads(before)


def ray_run(config: EvaluationBenchConfig) -> tuple[float, Any, str]:
    """The Ray run: ``(wall seconds, summary, where)``, on ``--ray`` or on a loopback head started
    here (its start is not timed)."""
    if config.ray is not None:
        wall_s, summary = timed(lambda: evaluate(eval_config(config, workers=0, ray=config.ray)))
        return wall_s, summary, config.ray
    with tempfile.TemporaryDirectory(prefix="homer-bench-ray-") as worker_tmp:
        with local_cluster(config.workers, env={"TMPDIR": worker_tmp}) as address:
            wall_s, summary = timed(lambda: evaluate(eval_config(config, workers=config.workers, ray=address)))
    return wall_s, summary, f"a loopback head with {config.workers} CPUs"


def run_bench(config: EvaluationBenchConfig) -> dict[str, Any]:
    """Serial, --workers and Ray runs of the same episodes, as the JSON ``homer bench evaluation`` prints."""
    serial_s, serial = serial_at_one_thread(config)
    reference = [episode_record(r) for r in serial.results]
    result: dict[str, Any] = {"task": config.task, "episodes": config.episodes, "policy": str(config.policy)}
    result["serial"] = section(serial_s, serial, None)
    pooled_s, pooled = timed(lambda: evaluate(eval_config(config, workers=config.workers)))
    result["workers"] = {"workers": config.workers, **section(pooled_s, pooled, reference)}
    if not config.skip_ray:
        ray_s, on_ray, where = ray_run(config)
        result["ray"] = {"cluster": where, **section(ray_s, on_ray, reference)}
    result["provenance"] = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_model": cpu_model(),
        "cpu_cores": cpu_cores(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "torch_threads": WORKER_TORCH_THREADS,
        "command": " ".join(["homer", *sys.argv[1:]]),
        "ray": _version("ray"),
        **software_versions(),
    }
    return result


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _main(args: argparse.Namespace) -> int:
    try:
        result = run_bench(config_from_args(EvaluationBenchConfig, args))
    except ValueError as exc:  # bad options, and a Ray cluster that cannot be used (RayClusterError)
        print(f"homer bench evaluation: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    parser = bench_subparsers.add_parser(
        "evaluation",
        help="one evaluation's wall time serial, on --workers processes and on Ray (prints JSON)",
        description="Evaluate the same episodes serially, on --workers processes and on a Ray cluster (--ray, "
        "or a loopback head started here); prints wall times, successes, whether the episodes equal the "
        "serial run's, and provenance.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, EvaluationBenchConfig)
    parser.set_defaults(func=_main)
