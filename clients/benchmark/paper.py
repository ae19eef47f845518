"""``homer benchmark paper``: the paper's main table (four methods on Cube, Dishwasher, Cabinet), end to end.

Stages: each task's whole-body and base + arm demonstrations (collected where missing), each
method's run folders per training seed (trained, resumed or reused, :mod:`.training`), each
(row, task, seed) evaluation cell (cached in ``paper.json`` by its settings), then the report. The
methods and the fair-compute rule: :mod:`.paper_settings`; the pipeline: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import sys
from dataclasses import asdict, replace
from pathlib import Path
from statistics import mean
from typing import Any

from homer.clients.benchmark.demos import DataInfo, ensure_data
from homer.clients.benchmark.generalization import policy_threads
from homer.clients.benchmark.paper_settings import (
    CHART_FILE,
    GOAL,
    GOAL_ROW,
    METHODS,
    PAPER_EPISODES,
    RESULTS_FILE,
    TABLE_FILE,
    TASKS,
    Method,
    PaperConfig,
    Row,
    add_arguments,
    check_config,
    config_from_namespace,
    data_path,
    method_trains,
    rows,
)
from homer.clients.benchmark.report import Table, bar_chart, markdown
from homer.clients.benchmark.stages import (
    BenchmarkError,
    CellCache,
    Stages,
    load_cell_cache,
    load_results,
    write_json,
)
from homer.clients.benchmark.training import ensure_run, run_stamp
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig
from homer.clients.sim.tasks import EVALUATION_SEED_START

from homer.config_cli import HelpFormatter, config_key

_LOGGER = logging.getLogger(__name__)


# -- 1. data and 2. training -----------------------------------------------------------------------
def ensure_all_data(config: PaperConfig, stages: Stages) -> dict[str, DataInfo]:
    """``{data folder: its demonstrations}`` of every selected (task, control)."""
    out: dict[str, DataInfo] = {}
    controls = dict.fromkeys(METHODS[m].control for m in config.methods)
    for task in config.tasks:
        for control in controls:
            path = data_path(config, task, control)
            with stages.stage(f"data {path}") as stage:
                out[str(path)] = ensure_data(
                    path,
                    task,
                    config.demos,
                    image_size=config.training.image_size,
                    no_collect=config.no_collect,
                    control=control,
                )
                stage.outcome = f"{config.demos} demonstrations of {out[str(path)].episodes}"
    return out


def _data(config: PaperConfig, data: dict[str, DataInfo], method: Method, task: str) -> DataInfo:
    return data[str(data_path(config, task, method.control))]


def ensure_all_runs(config: PaperConfig, data: dict[str, DataInfo], stages: Stages) -> dict[str, dict[str, Any]]:
    """``{"<task>/<run>": run record}`` of every selected method, task and training seed."""
    out: dict[str, dict[str, Any]] = {}
    for task in config.tasks:
        for seed in config.train_seeds:
            for name in config.methods:
                info = _data(config, data, METHODS[name], task)
                for run, train in method_trains(METHODS[name], config, task, info, seed).items():
                    key = f"{task}/{run}"
                    if key in out:
                        continue
                    with stages.stage(f"train {key}") as stage:
                        out[key] = ensure_run(train, run_stamp(train, info), config.reuse)
                        stage.outcome = {"train": "trained", "resume": "resumed", "reuse": "reused"}[out[key]["state"]]
    return out


# -- 3. evaluation ---------------------------------------------------------------------------------
def cell_name(row: str, task: str, seed: int) -> str:
    return f"{row}/{task}/seed{seed}"


def cell_runs(method: Method, config: PaperConfig, task: str, seed: int, data: dict[str, DataInfo]) -> list[str]:
    """The ``<task>/<run>`` keys of a cell's checkpoints: keypose first where there is one."""
    return [f"{task}/{run}" for run in method_trains(method, config, task, _data(config, data, method, task), seed)]


def cell_config(
    method: Method, row: Row, task: str, checkpoints: list[str], config: PaperConfig, data: DataInfo, runs: dict
) -> EvalConfig:
    """The evaluation of one cell: ``homer eval`` with the benchmark's settings and the row's agent."""
    paths = [Path(runs[key]["path"]) for key in checkpoints]
    agent = config.agent if row.regrasps is None else replace(config.agent, regrasps=row.regrasps)
    return EvalConfig(
        task=task,
        episodes=config.episodes,
        seed_start=EVALUATION_SEED_START if config.seed_start is None else config.seed_start,
        max_steps=config.max_steps,
        image_size=data.image_size,
        keypose=paths[0] if method.keypose_run is not None else None,
        dense=paths[-1],
        dense_only=method.keypose_run is None,
        salient_point="none",
        label=row.label,
        keep_going=True,
        workers=config.workers,
        ray=config.ray,
        agent=agent,
    )


def cell_key(row: str, task: str, seed: int, cell: EvalConfig, checkpoints: dict[str, str]) -> dict[str, Any]:
    """What a cell's episodes depend on: its evaluation config without the checkpoints' paths and
    where the episodes run, the checkpoints' SHA-256 and the torch thread count the policies ran at
    (it rounds their arithmetic differently, and close episodes go the other way)."""
    settings = config_key(cell)
    for name in ("keypose", "dense", "workers", "ray"):
        del settings[name]
    threads = policy_threads(cell)
    return {"row": row, "task": task, "seed": seed, "eval": settings, "checkpoints": checkpoints, "threads": threads}


def run_cells(
    config: PaperConfig, data: dict, runs: dict, document: dict, path: Path, stages: Stages, cache: CellCache
) -> None:
    """Evaluate every selected cell not cached with an equal key (in ``document`` or, taken into
    it, in a ``--cells-from`` folder), saving ``document`` after each."""
    cells: dict[str, Any] = document.setdefault("cells", {})
    for name in config.methods:
        method = METHODS[name]
        for row in rows(method):
            for task in config.tasks:
                info = _data(config, data, method, task)
                for seed in config.train_seeds:
                    checkpoints = cell_runs(method, config, task, seed, data)
                    cell = cell_config(method, row, task, checkpoints, config, info, runs)
                    key = cell_key(row.name, task, seed, cell, {k: runs[k]["sha256"] for k in checkpoints})
                    found = cache.find(cell_name(row.name, task, seed), key) if config.reuse else None
                    if found is not None:
                        cached, folder = found
                        if folder is not None:
                            with stages.stage(f"evaluate {cell_name(row.name, task, seed)}") as stage:
                                stage.outcome = f"{cached['successes']}/{cached['episodes']}, taken from {folder}"
                            cells[cell_name(row.name, task, seed)] = cached
                            write_json(path, document)
                        continue
                    with stages.stage(f"evaluate {cell_name(row.name, task, seed)}") as stage:
                        summary = evaluate(cell)[0]
                        stage.outcome = f"{summary.successes}/{summary.episodes}"
                    cells[cell_name(row.name, task, seed)] = {
                        "key": key,
                        "method": name,
                        "row": row.name,
                        "task": task,
                        "seed": seed,
                        "successes": summary.successes,
                        "episodes": summary.episodes,
                        "ci95": list(summary.ci95),
                        "mean_steps": summary.mean_steps,
                        "errors": sum(1 for r in summary.results if r.error),
                        "seconds": stage.seconds,
                        "software": summary.software,
                        "finished_at": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                        "results": [asdict(r) for r in summary.results],
                    }
                    write_json(path, document)


# -- 4. report -------------------------------------------------------------------------------------
def table_rows(config: PaperConfig) -> list[tuple[Method, Row]]:
    return [(METHODS[m], row) for m in config.methods for row in rows(METHODS[m])]


def build_table(config: PaperConfig, document: dict[str, Any]) -> Table:
    cells = document["cells"]
    grid = {
        row.name: {t: [cells[cell_name(row.name, t, s)] for s in config.train_seeds] for t in config.tasks}
        for _, row in table_rows(config)
    }
    per_seed = {r: {t: [c["successes"] for c in cs] for t, cs in by_task.items()} for r, by_task in grid.items()}
    errors = {r: {t: sum(c["errors"] for c in cs) for t, cs in by_task.items()} for r, by_task in grid.items()}
    notes = []
    crashed = [c for by_task in grid.values() for cs in by_task.values() for c in cs if c["errors"]]
    if crashed:
        first = next(r["error"] for r in crashed[0]["results"] if r["error"])
        notes.append(
            f"{sum(c['errors'] for c in crashed)} episode(s) crashed and count as failures (first: "
            f"{crashed[0]['row']} on {crashed[0]['task']}, seed {crashed[0]['seed']}: `{first[:160]}`); see {RESULTS_FILE}."
        )
    return Table(
        methods=[(row.name, row.label) for _, row in table_rows(config)],
        variants=[(t, TASKS[t]) for t in config.tasks],
        episodes=config.episodes,
        successes={r: {t: mean(ks) for t, ks in by_task.items()} for r, by_task in per_seed.items()},
        paper={row.name: dict(zip(TASKS, method.paper)) for method, row in table_rows(config)},
        paper_episodes=PAPER_EPISODES,
        goal_method=GOAL_ROW,
        goal=GOAL,
        errors=errors,
        notes=notes,
        per_seed=per_seed,
    )


def describe(config: PaperConfig, runs: dict[str, dict[str, Any]], data: dict[str, DataInfo]) -> str:
    """The settings in a paragraph: episodes, seeds, preset, data and each method's samples seen."""
    seed_start = EVALUATION_SEED_START if config.seed_start is None else config.seed_start
    task, seed = config.tasks[0], config.train_seeds[0]
    samples = []
    for name in config.methods:
        keys = cell_runs(METHODS[name], config, task, seed, data)
        detail = " + ".join(f"{runs[k]['step']} steps × {runs[k]['samples_seen'] // runs[k]['step']}" for k in keys)
        samples.append(f"{METHODS[name].label} {sum(runs[k]['samples_seen'] for k in keys):,} ({detail})")
    seeds = ", ".join(map(str, config.train_seeds))
    controls = dict.fromkeys(METHODS[m].control for m in config.methods)
    kinds = {"whole_body": ("whole-body", ""), "base_arm": ("base + arm", "_base_arm")}
    folders = ", ".join(f"{kinds[c][0]} from `{config.data}/<task>{kinds[c][1]}`" for c in controls)
    return (
        f"{config.episodes} episode{'s' if config.episodes != 1 else ''} per cell on the held-out seeds "
        f"{seed_start}..{seed_start + config.episodes - 1}"
        + (f", at most {config.max_steps} steps each" if config.max_steps else "")
        + f"; every policy trained with preset `{config.preset}` on {config.demos} scripted demonstrations per task "
        f"({folders}), training seed"
        f"{'s' if len(config.train_seeds) > 1 else ''} {seeds}"
        + (" (a cell: the seeds' mean, then each seed's)" if len(config.train_seeds) > 1 else "")
        + ". The DP baselines see as many training samples (steps × batch) as the HoMeR they are compared with; "
        f"samples seen on {TASKS[task]}, seed {seed}: "
        + "; ".join(samples)
        + "."
        + (
            f" HoMeR runs with the agent's missed-grasp retries (`--regrasps {config.agent.regrasps}`) and without "
            "(the paper's agent has none)."
            if "homer" in config.methods
            else ""
        )
    )


def run(config: PaperConfig) -> int:
    stages = Stages("homer benchmark paper")
    out = Path(config.out)
    results_path = out / RESULTS_FILE
    try:
        check_config(config)
        document = load_results(results_path, "paper") if config.reuse else {}
        cache = load_cell_cache(document.setdefault("cells", {}), config.cells_from, RESULTS_FILE, "paper")
        data = ensure_all_data(config, stages)
        runs = ensure_all_runs(config, data, stages)
    except BenchmarkError as exc:
        print(f"homer benchmark paper: {exc}", file=sys.stderr)
        return 2
    settings = {
        k: v for k, v in config_key(config).items() if k not in ("out", "cells_from", "workers", "ray", "reuse")
    }
    document.update(
        benchmark="paper",
        settings={**settings, "data_seeds": {path: info.seeds for path, info in data.items()}},
        runs=runs,
        paper={"episodes": PAPER_EPISODES, "successes": {m.name: dict(zip(TASKS, m.paper)) for m in METHODS.values()}},
        goal={"row": GOAL_ROW, "successes_of_20": GOAL},
    )
    run_cells(config, data, runs, document, results_path, stages, cache)
    table = build_table(config, document)
    document["goal"]["met"] = {t: table.goal_met(t) for t in config.tasks}
    document["stages"] = [asdict(s) for s in stages.done]
    write_json(results_path, document)
    title = "HoMeR and the baselines on the simulated tasks"
    goal_title = "HoMeR at least " + ", ".join(f"{GOAL[t]}/{PAPER_EPISODES} on {TASKS[t]}" for t in config.tasks)
    text = markdown(table, title, describe(config, runs, data), goal_title=goal_title, paper_beside=True)
    (out / TABLE_FILE).write_text(text)
    chart_title = f"{title} ({config.episodes} episodes per cell, preset {config.preset})"
    bar_chart(table, out / CHART_FILE, chart_title, xlabel=f"task ({config.demos} scripted demonstrations each)")
    print(text)
    print(stages.summary(), file=sys.stderr)
    _LOGGER.info("homer benchmark paper: wrote %s, %s, %s", out / TABLE_FILE, results_path, out / CHART_FILE)
    return 0


def register_benchmark(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "paper",
        help="the paper's main table (4 methods x Cube, Dishwasher, Cabinet)",
        description="Train DP (B+A), DP (WBC), HoMeR (B+A) and HoMeR on each task's scripted demonstrations "
        "and evaluate them (the paper's main table).",
        usage="homer benchmark paper [options]",
        formatter_class=HelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=lambda args: run(config_from_namespace(args)))
