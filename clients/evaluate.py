"""``homer eval``: the hybrid agent in the simulator on held-out seeds, in-process or ``--remote``.

Both run the same ``homer_policy.agent.HybridAgent`` (remote: through the three services), so they
give the same episodes for the same seeds; in-process, ``--workers N`` spreads them over processes
(:mod:`homer.clients.evaluation.workers`, by default one per core) and ``--ray ADDRESS`` over the machines
of a Ray cluster (:mod:`homer.clients.evaluation.on_ray`). Seeds, salient points, outputs, failures:
docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import asdict

from homer.clients.evaluation.config import EvalConfig, resolve_checkpoints, resolve_workers, task_label
from homer.clients.evaluation.on_ray import map_on_ray
from homer.clients.evaluation.results import TABLE_HEADER, EpisodeResult, EvalSummary, summarize, write_results
from homer.clients.evaluation.runner import EpisodeRunner, make_env, prepare_runner
from homer.clients.evaluation.workers import WORKER_TORCH_THREADS, map_in_workers
from homer.clients.remote import RemoteStack
from homer_client.channel import ServiceError
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args


def evaluate(config: EvalConfig, remote: RemoteStack | None = None) -> list[EvalSummary]:
    """Evaluate as ``config`` says.

    With ``config.remote.remote``, ``remote`` may be a connected :class:`RemoteStack` to use
    instead of connecting from ``config.remote`` (it stays open: the caller closes it). The
    environment and a stack connected here are closed however the evaluation ends. In-process,
    ``config.workers`` > 1 runs the episodes on that many processes, and ``config.ray`` on the
    actors of a Ray cluster (:func:`_evaluate_in_workers`).
    """
    workers = resolve_workers(config)
    keypose_dir, dense_dir = resolve_checkpoints(config)
    overrides = [
        flag
        for flag, value in (
            ("--execute-steps", config.execute_steps),
            ("--inference-samples", config.inference_samples),
        )
        if value is not None
    ]
    if config.remote.remote and overrides:
        raise ValueError(
            f"{', '.join(overrides)}: in-process only; with --remote the policy server's dense checkpoint "
            "decides (its config.json's model_config)"
        )
    if workers > 1 or config.ray is not None:
        return [_evaluate_in_workers(keypose_dir, dense_dir, config, workers)]
    owns_remote = False
    if not config.remote.remote:
        remote = None
    elif remote is None:
        remote = RemoteStack.connect(config.remote, keypoints=config.salient_point in ("auto", "keypoints"))
        owns_remote = True
    try:
        env = make_env(config, remote)
    except BaseException:
        if owns_remote:
            remote.close()
        raise
    try:
        runner = prepare_runner(env, remote, keypose_dir, dense_dir, config)
        results: list[EpisodeResult] = []
        bar = tqdm(range(config.episodes), desc=f"eval {config.task}", unit="episode", file=sys.stderr)
        for i in bar:
            results.append(runner.episode(i))
            bar.set_postfix(success=f"{sum(r.success for r in results)}/{len(results)}")
        return [summarize(task_label(config), runner.label, results)]
    finally:
        env.close()
        if owns_remote:
            remote.close()


def _evaluate_in_workers(
    keypose_dir: str | None, dense_dir: str | None, config: EvalConfig, workers: int
) -> EvalSummary:
    """The in-process episodes of :func:`evaluate` on ``workers`` processes, or with ``config.ray``
    on that many Ray actors (0: the cluster's CPUs), in seed order."""
    bar = tqdm(total=config.episodes, desc=f"eval {config.task}", unit="episode", file=sys.stderr)
    done: list[EpisodeResult] = []

    def on_result(item: tuple[str, EpisodeResult]) -> None:
        done.append(item[1])
        bar.set_postfix(success=f"{sum(r.success for r in done)}/{len(done)}", refresh=False)
        bar.update()

    try:
        episodes = (_episode_in_worker, config.episodes, workers, on_result)
        if config.ray is not None:  # the checkpoints travel by content: the cluster cannot read these paths
            items = map_on_ray(config.ray, _prepare_in_worker, (keypose_dir, dense_dir), (config,), *episodes)
        else:
            items = map_in_workers(_prepare_in_worker, (keypose_dir, dense_dir, config), *episodes)
    finally:
        bar.close()
    summary = summarize(task_label(config), items[0][0], [result for _, result in items])
    return dataclasses.replace(summary, software={**summary.software, "torch_threads": WORKER_TORCH_THREADS})


def _prepare_in_worker(keypose_dir: str | None, dense_dir: str | None, config: EvalConfig) -> EpisodeRunner:
    """A worker's environment and agent, made once for the episodes it runs."""
    env = make_env(config, None)
    return prepare_runner(env, None, keypose_dir, dense_dir, config)


def _episode_in_worker(runner: EpisodeRunner, i: int) -> tuple[str, EpisodeResult]:
    """A worker's episode ``i``, with the policy's label (the parent has no agent to ask)."""
    return runner.label, runner.episode(i)


def _run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(EvalConfig, args)
        summaries = evaluate(config)
    except ValueError as exc:
        print(f"homer eval: {exc}", file=sys.stderr)
        return 2
    except ServiceError as exc:  # a service down past the retry deadline, or refusing a call
        print(f"homer eval: {exc}", file=sys.stderr)
        return 1
    if config.out is not None:
        write_results(summaries, config.out)
    if config.json:
        print(json.dumps([{k: v for k, v in asdict(s).items() if k != "results"} for s in summaries], indent=2))
    else:
        print(TABLE_HEADER)
        for summary in summaries:
            print(summary.table_row())
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy in simulation (in-process or --remote)",
        usage="homer eval --task TASK [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, EvalConfig)
    parser.set_defaults(func=_run)
