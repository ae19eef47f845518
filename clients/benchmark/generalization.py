"""``homer benchmark generalization``: the paper's Cube generalization table, end to end.

Four methods (:mod:`.settings`) trained on the same scripted ``cube`` demonstrations (:mod:`.training`)
and evaluated on four Cube variants, each cell not cached with equal settings by ``evaluate``; then
the report. The pipeline and its caches: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import logging
import statistics
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any

from homer.clients.benchmark.demos import DataInfo
from homer.clients.benchmark.report import Table, bar_chart, markdown
from homer.clients.benchmark.settings import (
    CHART_FILE,
    GOAL,
    GOAL_METHOD,
    METHODS,
    PAPER_EPISODES,
    RESULTS_FILE,
    TABLE_FILE,
    VARIANTS,
    BenchmarkError,
    GeneralizationConfig,
    Method,
    Variant,
    add_arguments,
    check_config,
    config_from_namespace,
    ensure_data,
    ensure_runs,
    policy_runs,
    runs_needed,
)
from homer.clients.benchmark.stages import CellCache, load_cell_cache, load_results, write_json
from homer.clients.benchmark.training import seed_suffix
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig, resolve_workers
from homer.clients.evaluation.workers import WORKER_TORCH_THREADS
from homer.clients.remote import RemoteConfig
from homer.clients.sim.tasks import EVALUATION_SEED_START, make_task
from homer.services.launcher import service_process
from homer_client.channel import token_or_env
from tqdm import tqdm

from homer.config_cli import HelpFormatter, config_key

_LOGGER = logging.getLogger(__name__)


# -- 3. evaluation ---------------------------------------------------------------------------------
def cell_name(method: str, variant: str, seed: int = 0) -> str:
    """``method/variant``, and ``/seed<k>`` for training seed k > 0."""
    return f"{method}/{variant}" + (f"/seed{seed}" if seed else "")


def cell_config(
    method: Method,
    variant: Variant,
    config: GeneralizationConfig,
    data: DataInfo,
    runs: dict[str, dict[str, Any]],
    policy_server: str | None,
) -> EvalConfig:
    """The evaluation of one (method, variant) cell: ``homer eval`` with the benchmark's settings."""
    services = config.services
    points = method.conditioned and config.salient_point == "keypoints"  # asks a keypoint backend
    remote = RemoteConfig()
    if services.remote:  # the cell's policy server holds the checkpoints
        assert policy_server is not None
        remote = RemoteConfig(
            remote=True,
            wbc=services.wbc,
            policy_server=policy_server,
            keypoints=services.keypoints,
            keypoint_server_backend=config.keypoint_backend if points else "",
            token=services.token,
            timeout_s=services.timeout_s,
        )
    local = not services.remote
    return EvalConfig(
        task=variant.task,
        target=variant.target,
        episodes=config.episodes,
        seed_start=EVALUATION_SEED_START if config.seed_start is None else config.seed_start,
        max_steps=config.max_steps,
        image_size=data.image_size,
        keypose=Path(runs[method.keypose_run]["path"]) if local and method.keypose_run is not None else None,
        dense=Path(runs[method.dense_run]["path"]) if local else None,
        dense_only=method.keypose_run is None,
        salient_point=config.salient_point if method.conditioned else "none",
        keypoint_backend=config.keypoint_backend if points else EvalConfig.keypoint_backend,
        label=method.label,
        keep_going=True,
        workers=config.workers,
        ray=config.ray,
        agent=config.agent,
        remote=remote,
    )


# Where a cell's services are, its secret and how long it waits for them do not change its episodes.
_CONNECTION_FIELDS = ("wbc", "policy_server", "keypoints", "token", "timeout_s", "retry_deadline_s")


def cell_key(method: str, variant: str, cell: EvalConfig, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What a cell's episodes depend on; a cached cell is reused only when its key is equal.

    The cell's evaluation config (every agent option included) without the connection details
    and where its episodes run, its checkpoints by the SHA-256 of their weights, and, in-process,
    the torch thread count the policies run at (one on workers or Ray): it rounds their arithmetic
    differently, and close episodes go the other way."""
    settings = config_key(cell)
    del settings["keypose"], settings["dense"]  # the checkpoints count by their weights, below
    del settings["workers"], settings["ray"]  # the episodes equal a serial run's at the same threads
    for name in _CONNECTION_FIELDS:
        del settings["remote"][name]
    remote = cell.remote.remote
    threads = policy_threads(cell)
    return {
        "method": method,
        "variant": variant,
        "eval": settings,
        "checkpoints": {run: runs[run]["sha256"] for run in policy_runs(METHODS[method], remote)},
        "inference_threads": 0 if remote else threads,
    }


def policy_threads(cell: EvalConfig) -> int:
    """The torch threads an in-process cell's policies run at: one on workers or Ray, else this process's."""
    import torch  # the policy extra; `homer --help` stays without it

    return WORKER_TORCH_THREADS if cell.ray is not None or resolve_workers(cell) > 1 else torch.get_num_threads()


@contextmanager
def policy_server(
    method: Method, config: GeneralizationConfig, runs: dict[str, dict[str, Any]]
) -> Iterator[str | None]:
    """A ``homer policy serve`` for ``method``'s checkpoints with ``--remote``; None in-process."""
    if not config.services.remote:
        yield None
        return
    keypose, dense = policy_runs(method, remote=True)
    token = token_or_env(config.services.token)
    arguments = ["--keypose", runs[keypose]["path"], "--dense", runs[dense]["path"], "--device", "cpu"]
    with service_process("policy", arguments, token=token) as service:
        yield service.address


def run_cells(
    config: GeneralizationConfig,
    data: DataInfo,
    runs_by_seed: dict[int, dict[str, dict[str, Any]]],
    document: dict[str, Any],
    results_path: Path,
    cache: CellCache,
) -> tuple[int, int]:
    """Evaluate every selected cell (per training seed) not cached with an equal key (in
    ``document`` or, taken into it, in a ``--cells-from`` folder); returns (evaluated, reused)."""
    cells: dict[str, Any] = document.setdefault("cells", {})
    evaluated = reused = 0
    total = len(config.methods) * len(config.variants) * len(runs_by_seed)
    bar = tqdm(total=total, desc="generalization", unit="cell", file=sys.stderr)
    for (seed, runs), method_name in itertools.product(runs_by_seed.items(), config.methods):
        method = METHODS[method_name]
        todo = []
        for variant_name in config.variants:
            variant = VARIANTS[variant_name]
            # the key does not depend on the policy server's address, so any stands in for it here
            key = cell_key(method_name, variant_name, cell_config(method, variant, config, data, runs, ""), runs)
            found = cache.find(cell_name(method_name, variant_name, seed), key) if config.reuse else None
            if found is not None:
                cells[cell_name(method_name, variant_name, seed)] = found[0]
                reused += 1
                bar.update(1)
            else:
                todo.append((variant, key))
        if not todo:
            continue
        with policy_server(method, config, runs) as address:
            for variant, key in todo:
                bar.set_description(f"generalization {method.label} / {variant.label}")
                summary = evaluate(cell_config(method, variant, config, data, runs, address))[0]
                options = {"target": variant.target} if variant.target else {}
                cells[cell_name(method.name, variant.name, seed)] = {
                    "key": key,
                    "method": method.name,
                    "variant": variant.name,
                    "seed": seed,
                    "task": variant.task,
                    "task_options": options,
                    "prompt": make_task(variant.task, **options).prompt(),
                    "successes": summary.successes,
                    "episodes": summary.episodes,
                    "success_rate": summary.success_rate,
                    "ci95": list(summary.ci95),
                    "mean_steps": summary.mean_steps,
                    "mean_step_ms": summary.mean_step_ms,
                    "errors": sum(1 for r in summary.results if r.error),
                    "software": summary.software,
                    "finished_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                    "results": [asdict(r) for r in summary.results],
                }
                write_json(results_path, document)
                evaluated += 1
                bar.update(1)
                bar.set_postfix(last=f"{summary.successes}/{summary.episodes}")
    bar.close()
    return evaluated, reused


# -- 4. report -------------------------------------------------------------------------------------
def build_table(config: GeneralizationConfig, document: dict[str, Any]) -> Table:
    cells = document["cells"]
    methods = [(m, METHODS[m].label) for m in config.methods]
    variants = [(v, VARIANTS[v].label) for v in config.variants]
    seeds = config.train_seeds
    per_seed = {
        m: {v: [cells[cell_name(m, v, s)]["successes"] for s in seeds] for v in config.variants} for m in config.methods
    }
    successes = {m: {v: statistics.mean(ks) for v, ks in row.items()} for m, row in per_seed.items()}
    errors = {
        m: {v: sum(cells[cell_name(m, v, s)]["errors"] for s in seeds) for v in config.variants} for m in config.methods
    }
    paper = {m: dict(zip(VARIANTS, METHODS[m].paper)) for m in config.methods}
    notes = []
    crashed = [
        (m, v, s) for m in config.methods for v in config.variants for s in seeds if cells[cell_name(m, v, s)]["errors"]
    ]
    if crashed:
        m, v, s = crashed[0]
        first = next(r["error"] for r in cells[cell_name(m, v, s)]["results"] if r["error"])
        notes.append(
            f"{sum(cells[cell_name(*c)]['errors'] for c in crashed)} episode(s) crashed and count as failures "
            f"(first: {METHODS[m].label} on {VARIANTS[v].label}: `{first[:160]}`); see {RESULTS_FILE}."
        )
    return Table(
        methods, variants, config.episodes, successes, paper, PAPER_EPISODES, GOAL_METHOD, GOAL, errors, notes, per_seed
    )


def describe(config: GeneralizationConfig, document: dict[str, Any]) -> str:
    settings = document["settings"]
    seed_start = settings["seed_start"]
    where = "through the services (`--remote`)" if config.services.remote else "in-process"
    point = (
        f"the `{config.keypoint_backend}` keypoint backend"
        if config.salient_point == "keypoints"
        else "the true object centre (oracle)"
    )
    seeds = "" if config.train_seeds == (0,) else f", training seeds {', '.join(map(str, config.train_seeds))}"
    return (
        f"{config.episodes} episode{'s' if config.episodes != 1 else ''} per cell on the held-out seeds {seed_start}..{seed_start + config.episodes - 1}"
        + (f", at most {config.max_steps} steps each" if config.max_steps else "")
        + f"; every policy trained with preset `{config.preset}` on {config.demos} scripted `cube` demonstrations "
        f"(green cube only) from `{config.data}`{seeds}; evaluation {where}; the Cond methods' salient point from {point}, "
        'prompted with the task\'s object ("green cube", "red cube").'
    )


def run(config: GeneralizationConfig) -> int:
    try:
        check_config(config)
        out = Path(config.out)
        results_path = out / RESULTS_FILE
        document = load_results(results_path, "generalization") if config.reuse else {}
        cache = load_cell_cache(document.setdefault("cells", {}), config.cells_from, RESULTS_FILE, "generalization")
        data = ensure_data(config)
        needed = runs_needed(config.methods, config.services.remote)
        runs_by_seed = {seed: ensure_runs(config, data, needed, seed) for seed in config.train_seeds}
    except BenchmarkError as exc:
        print(f"homer benchmark generalization: {exc}", file=sys.stderr)
        return 2
    document.update(
        benchmark="generalization",
        settings={
            "data": str(data.path),
            "episodes_in_data": data.episodes,
            "demos": config.demos,
            "train_seeds": data.seeds,
            "training_seeds": list(config.train_seeds),
            "preset": config.preset,
            "episodes": config.episodes,
            "max_steps": config.max_steps,
            "seed_start": EVALUATION_SEED_START if config.seed_start is None else config.seed_start,
            "salient_point": config.salient_point,
            "keypoint_backend": config.keypoint_backend,
            "remote": bool(config.services.remote),
            "methods": list(config.methods),
            "variants": list(config.variants),
        },
        runs={run + seed_suffix(seed): r for seed, runs in runs_by_seed.items() for run, r in runs.items()},
        paper={
            "episodes": PAPER_EPISODES,
            "successes": {m.name: dict(zip(VARIANTS, m.paper)) for m in METHODS.values()},
        },
        goal={"method": GOAL_METHOD, "successes_of_20": GOAL},
    )
    document.setdefault("cells", {})
    evaluated, reused = run_cells(config, data, runs_by_seed, document, results_path, cache)
    table = build_table(config, document)
    document["goal"]["met"] = {v: table.goal_met(v) for v in config.variants}
    write_json(results_path, document)
    title = "HoMeR generalization on the Cube variants"
    text = markdown(table, title, describe(config, document))
    (out / TABLE_FILE).write_text(text)
    bar_chart(table, out / CHART_FILE, f"{title} ({config.episodes} episodes per cell, preset {config.preset})")
    print(text)
    _LOGGER.info(
        "homer benchmark generalization: %d cell(s) evaluated, %d reused; wrote %s, %s, %s",
        evaluated,
        reused,
        out / TABLE_FILE,
        results_path,
        out / CHART_FILE,
    )
    return 0


def register_benchmark(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "generalization",
        help="the paper's Cube generalization table (4 methods x 4 variants)",
        description="Train four methods on scripted cube demonstrations and evaluate them on four Cube variants "
        "(the paper's generalization table).",
        usage="homer benchmark generalization [options]",
        formatter_class=HelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=lambda args: run(config_from_namespace(args)))
