"""What ``homer benchmark paper`` compares (the paper's four methods on Cube, Dishwasher and Cabinet,
the goal), :class:`PaperConfig`, from which its options are derived, and each method's run folders
with their ``homer train`` configs, the DP baselines' steps matching their HoMeR's samples seen.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from homer.clients.benchmark.demos import Control, DataInfo
from homer.clients.benchmark.settings import PresetName, names_option, parse_seeds
from homer.clients.benchmark.stages import add_reuse_flags, check_seed_start, parse_folders
from homer.clients.benchmark.training import (
    PolicyTrainConfig,
    TrainingConfig,
    check_training,
    samples_seen,
    seed_suffix,
    train_config,
)

from homer.config_cli import add_config_arguments, config_from_args, option, whole_number
from homer_policy.agent import AgentConfig
from homer_policy.train.cli import build_configs

PAPER_EPISODES = 20
RESULTS_FILE = "paper.json"
TABLE_FILE = "paper.md"
CHART_FILE = "paper.png"

TASKS: dict[str, str] = {"cube": "Cube", "dishwasher": "Dishwasher", "cabinet": "Cabinet"}
# run folder -> (policy, its train config's options beyond the shared data, preset and steps)
RUNS: dict[str, tuple[str, dict[str, bool]]] = {
    "keypose": ("keypose", {}),
    "dense": ("dense", {}),
    "dense_all_steps": ("dense", {"all_steps": True}),
}


@dataclass(frozen=True)
class Row:
    """One row of the table: a method evaluated with one agent setting."""

    name: str
    label: str
    regrasps: int | None = None  # the agent's missed-grasp retries (None: --regrasps, default 4)


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    paper: tuple[int, ...]  # the paper's successes out of 20, in TASKS order
    control: Control  # which demonstrations: whole-body or decoupled base + arm
    keypose_run: str | None  # None: the dense policy alone on every step (the DP baselines)
    dense_run: str
    fair_to: str | None = None  # a DP baseline: the HoMeR method whose samples seen it matches
    rows: tuple[Row, ...] = ()


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("dp_ba", "DP (B+A)", (5, 5, 9), "base_arm", None, "dense_all_steps", "homer_ba"),
        Method("dp_wbc", "DP (WBC)", (9, 9, 11), "whole_body", None, "dense_all_steps", "homer"),
        Method("homer_ba", "HoMeR (B+A)", (10, 10, 12), "base_arm", "keypose", "dense"),
        Method(
            "homer",
            "HoMeR",
            (18, 13, 17),
            "whole_body",
            "keypose",
            "dense",
            rows=(Row("homer", "HoMeR"), Row("homer_no_retries", "HoMeR (no retries)", regrasps=0)),
        ),
    )
}
GOAL_ROW = "homer"
GOAL = dict(zip(TASKS, (19, 15, 19)))  # of 20


def rows(method: Method) -> tuple[Row, ...]:
    return method.rows or (Row(method.name, method.label),)


# -- configuration ---------------------------------------------------------------------------------
_positive = whole_number(1)


@dataclass(frozen=True)
class PaperConfig:
    """What ``homer benchmark paper`` trains, evaluates and reports."""

    data: Path = field(default=Path("data"), metadata=option(metavar="DIR"))
    """demonstrations: DIR/<task>[_base_arm], collected if missing"""
    runs: Path = field(default=Path("runs/paper"), metadata=option(metavar="DIR"))
    """run folders at DIR/<task>/<run>"""
    out: Path = field(default=Path("out/paper"), metadata=option(metavar="DIR"))
    """folder for paper.md/.json/.png"""
    cells_from: tuple[Path, ...] = field(default=(), metadata=option(parse=parse_folders, metavar="DIR,DIR"))
    """also reuse the equal cells of these --out folders"""
    tasks: tuple[str, ...] = field(
        default=tuple(TASKS), metadata=option(parse=names_option("task", TASKS), metavar="A,B")
    )
    """tasks"""
    methods: tuple[str, ...] = field(
        default=tuple(METHODS), metadata=option(parse=names_option("method", METHODS), metavar="A,B")
    )
    """methods to run"""
    demos: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """demonstrations per task to train on"""
    episodes: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """evaluation episodes per (method, task, seed) cell"""
    train_seeds: tuple[int, ...] = field(default=(0,), metadata=option(parse=parse_seeds, metavar="A,B"))
    """training seeds (a cell each; the table: their mean)"""
    preset: PresetName = "cpu"
    """model and training sizes of every policy"""
    seed_start: int | None = field(default=None, metadata=option(metavar="SEED"))
    """first evaluation seed (default: the held-out range, 100000)"""
    max_steps: int | None = field(default=None, metadata=option(parse=_positive, metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    workers: int = field(default=0, metadata=option(parse=whole_number(0), metavar="N"))
    """evaluation processes (--ray: actors); 0: all cores"""
    ray: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """evaluate on this Ray cluster's actors (e.g. auto)"""
    reuse: bool = field(default=True, metadata=option(cli=False))
    """reuse finished checkpoints and cached cells with the same settings (--reuse, --retrain)"""
    no_collect: bool = False
    """fail (exit 2) instead of collecting missing demonstrations"""
    agent: AgentConfig = field(default_factory=AgentConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options: :class:`PaperConfig`'s, and the --reuse/--retrain pair."""
    add_config_arguments(parser, PaperConfig)
    add_reuse_flags(parser, "train and evaluate all again")


def config_from_namespace(args: argparse.Namespace) -> PaperConfig:
    return config_from_args(PaperConfig, args, reuse=args.reuse)


def check_config(config: PaperConfig) -> None:
    check_seed_start(config.seed_start)
    check_training(config.training)


# -- data and run folders --------------------------------------------------------------------------
def data_path(config: PaperConfig, task: str, control: Control) -> Path:
    """``<data>/<task>`` (whole-body) or ``<data>/<task>_base_arm``."""
    return Path(config.data) / (task + ("_base_arm" if control == "base_arm" else ""))


def run_name(run: str, control: Control, seed: int) -> str:
    """A run folder's name under ``<runs>/<task>``: ``dense``, ``dense_base_arm_seed1``, ..."""
    return run + ("_base_arm" if control == "base_arm" else "") + seed_suffix(seed)


def _train(
    run: str, control: Control, config: PaperConfig, task: str, data: DataInfo, seed: int, steps: int | None
) -> PolicyTrainConfig:
    policy, options = RUNS[run]
    out = Path(config.runs) / task / run_name(run, control, seed)
    return train_config(
        policy,
        options,
        data=data,
        out=out,
        preset=config.preset,
        demos=config.demos,
        training=config.training,
        seed=seed,
        steps=steps,
    )


def fair_steps(reference: Sequence[PolicyTrainConfig], baseline: PolicyTrainConfig) -> int:
    """The baseline's steps for the samples seen of the ``reference`` runs (keypose steps x batch +
    dense steps x batch): ceil(samples / the baseline's batch size)."""
    samples = sum(samples_seen(train) for train in reference)
    return math.ceil(samples / build_configs(baseline)[1].batch_size)


def method_trains(
    method: Method, config: PaperConfig, task: str, data: DataInfo, seed: int
) -> dict[str, PolicyTrainConfig]:
    """``{run folder name: train config}`` of ``method`` on ``task`` for training seed ``seed``; a
    DP baseline's steps match the samples seen of its HoMeR (``fair_to``) on the same data."""
    control = method.control
    if method.fair_to is None:
        runs = [r for r in (method.keypose_run, method.dense_run) if r is not None]
        return {run_name(r, control, seed): _train(r, control, config, task, data, seed, None) for r in runs}
    reference = method_trains(METHODS[method.fair_to], config, task, data, seed)
    steps = fair_steps(list(reference.values()), _train(method.dense_run, control, config, task, data, seed, None))
    return {
        run_name(method.dense_run, control, seed): _train(method.dense_run, control, config, task, data, seed, steps)
    }
