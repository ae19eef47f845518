"""What the generalization benchmark compares (methods, Cube variants, the goal),
:class:`GeneralizationConfig`, from which ``homer benchmark generalization``'s options are derived,
and its data and run folders in the terms of :mod:`.training`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from homer.clients.benchmark import demos, stages, training
from homer.clients.benchmark.demos import DataInfo
from homer.clients.benchmark.stages import BenchmarkError
from homer.clients.benchmark.training import PolicyTrainConfig, TrainingConfig
from homer.clients.remote import RemoteConfig

from homer.config_cli import add_config_arguments, config_from_args, option, whole_number
from homer_policy.agent import AgentConfig
from homer_policy.config import PRESETS, KeyposeConfig
from homer_policy.train.cli import build_configs

PAPER_EPISODES = 20
RESULTS_FILE = "generalization.json"
TABLE_FILE = "generalization.md"
CHART_FILE = "generalization.png"
TRAIN_TASK = "cube"


@dataclass(frozen=True)
class Variant:
    name: str
    task: str
    target: str | None  # cube_specified's named cube
    label: str


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    keypose_run: str | None  # None: the dense policy alone (DP (WBC))
    dense_run: str  # DP (WBC) learns every step of the demonstrations; HoMeR only the dense segments
    conditioned: bool
    paper: tuple[int, ...]  # the paper's successes out of 20, in VARIANTS order


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("cube", "cube", None, "Cube"),
        Variant("cube_size", "cube_size", None, "Cube (size)"),
        Variant("cube_distractor", "cube_distractor", None, "Cube (distractor)"),
        Variant("cube_specified_red", "cube_specified", "red", "Cube (red, novel colour)"),
    )
}
METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("dp", "DP (WBC)", None, "dense_all_steps", False, (9, 6, 9, 6)),
        Method("homer", "HoMeR", "keypose", "dense", False, (18, 16, 4, 2)),
        Method("homer_cond_noaugs", "HoMeR-Cond-NoAugs", "keypose_cond_noaugs", "dense", True, (18, 12, 2, 2)),
        Method("homer_cond", "HoMeR-Cond", "keypose_cond", "dense", True, (16, 14, 15, 16)),
    )
}
GOAL_METHOD = "homer_cond"
GOAL = dict(zip(VARIANTS, (19, 17, 16, 17)))  # of 20: one above the best paper figure per column

# run folder -> ``homer train`` policy and flags
# run folder -> (policy, its train config's options beyond the shared data, preset and steps)
RUNS: dict[str, tuple[str, dict[str, Any]]] = {
    "dense": ("dense", {}),
    "dense_all_steps": ("dense", {"all_steps": True}),
    "keypose": ("keypose", {}),
    "keypose_cond_noaugs": ("keypose", {"cond": True, "augmentations": False}),
    "keypose_cond": ("keypose", {"cond": True}),
}


# -- configuration ---------------------------------------------------------------------------------
def names_option(kind: str, table: dict[str, Any]) -> Callable[[str], tuple[str, ...]]:
    """An ``option(parse=...)`` for a comma-separated list of names from ``table``."""

    def parse(text: str) -> tuple[str, ...]:
        names = [n.strip() for n in text.split(",") if n.strip()]
        unknown = [n for n in names if n not in table]
        if unknown or not names:
            raise argparse.ArgumentTypeError(
                f"unknown {kind} {', '.join(map(repr, unknown)) or '(none given)'}; choose from {','.join(table)}"
            )
        return tuple(dict.fromkeys(names))

    return parse


def parse_seeds(text: str) -> tuple[int, ...]:
    """'0,1,2' -> (0, 1, 2): training seeds, whole numbers >= 0."""
    try:
        seeds = tuple(dict.fromkeys(int(s) for s in text.split(",") if s.strip()))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 0,1,2, got {text!r}") from None
    if not seeds or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected seeds >= 0 like 0,1,2, got {text!r}")
    return seeds


_positive = whole_number(1)
PresetName = Literal[PRESETS]  # type: ignore[valid-type]


@dataclass(frozen=True)
class ServicesConfig:
    """remote evaluation through the services"""

    remote: bool = False
    """through the services, a policy server per method"""
    wbc: str = field(default=RemoteConfig.wbc, metadata=option(metavar="ADDR"))
    """WBC service address"""
    keypoints: str = field(default=RemoteConfig.keypoints, metadata=option(metavar="ADDR"))
    """keypoint server address"""
    token: str | None = field(default=None, metadata=option(metavar="TOKEN"))
    """shared-secret token for the services (or HOMER_TOKEN)"""
    timeout_s: float = field(default=RemoteConfig.timeout_s, metadata=option(metavar="S"))
    """deadline of each remote call, s"""


@dataclass(frozen=True)
class GeneralizationConfig:
    """What ``homer benchmark generalization`` trains, evaluates and reports."""

    data: Path = field(default=Path("data/cube"), metadata=option(metavar="DIR"))
    """cube demonstrations (collected if missing)"""
    runs: Path = field(default=Path("runs/generalization"), metadata=option(metavar="DIR"))
    """folder of the five run folders"""
    out: Path = field(default=Path("out/generalization"), metadata=option(metavar="DIR"))
    """folder for generalization.md/.json/.png"""
    cells_from: tuple[Path, ...] = field(default=(), metadata=option(parse=stages.parse_folders, metavar="DIR,DIR"))
    """also reuse the equal cells of these --out folders"""
    demos: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """cube demonstrations to train on"""
    episodes: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """evaluation episodes per (method, variant) cell"""
    train_seeds: tuple[int, ...] = field(default=(0,), metadata=option(parse=parse_seeds, metavar="A,B"))
    """training seeds (a cell each; the table: their mean)"""
    preset: PresetName = "cpu"
    """model and training sizes of every policy"""
    methods: tuple[str, ...] = field(
        default=tuple(METHODS), metadata=option(parse=names_option("method", METHODS), metavar="A,B")
    )
    """methods to run"""
    variants: tuple[str, ...] = field(
        default=tuple(VARIANTS), metadata=option(parse=names_option("variant", VARIANTS), metavar="A,B")
    )
    """variants"""
    seed_start: int | None = field(default=None, metadata=option(metavar="SEED"))
    """first evaluation seed (default: the held-out range, 100000)"""
    max_steps: int | None = field(default=None, metadata=option(parse=_positive, metavar="N"))
    """cap episodes at N steps (default: the task's limit)"""
    reuse: bool = field(default=True, metadata=option(cli=False))
    """reuse finished checkpoints and cached cells with the same settings (--reuse, --retrain)"""
    no_collect: bool = False
    """fail (exit 2) instead of collecting missing demonstrations"""
    salient_point: Literal["keypoints", "oracle"] = field(default="keypoints", metadata=option(metavar="SOURCE"))
    """the Cond methods' point: keypoints or oracle"""
    keypoint_backend: str = field(default="color", metadata=option(metavar="NAME"))
    """keypoint backend of the salient points"""
    workers: int = field(default=0, metadata=option(parse=whole_number(0), metavar="N"))
    """evaluation processes (--ray: actors); 0: all cores"""
    ray: str | None = field(default=None, metadata=option(metavar="ADDRESS"))
    """evaluate on the Ray cluster at HOST:PORT (in-process only)"""
    agent: AgentConfig = field(default_factory=AgentConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    services: ServicesConfig = field(default_factory=ServicesConfig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options: :class:`GeneralizationConfig`'s, and the --reuse/--retrain pair."""
    add_config_arguments(parser, GeneralizationConfig)
    stages.add_reuse_flags(parser, "delete the run folders and cells, then do all again")


def config_from_namespace(args: argparse.Namespace) -> GeneralizationConfig:
    """The config of parsed ``homer benchmark generalization`` arguments."""
    return config_from_args(GeneralizationConfig, args, reuse=args.reuse)


def check_config(config: GeneralizationConfig) -> None:
    stages.check_seed_start(config.seed_start)
    training.check_training(config.training)
    if config.services.timeout_s <= 0:
        raise BenchmarkError(f"--timeout-s must be positive, got {config.services.timeout_s}")
    if config.services.remote and (config.ray is not None or config.workers > 1):
        raise BenchmarkError("--workers and --ray: in-process only; with --remote the episodes run one after another")


def policy_runs(method: Method, remote: bool) -> list[str]:
    # the policy server needs a keypose checkpoint even for DP (WBC), which never asks it
    keypose = method.keypose_run or (METHODS["homer"].keypose_run if remote else None)
    return [r for r in (keypose, method.dense_run) if r is not None]


def runs_needed(methods: Sequence[str], remote: bool) -> list[str]:
    runs: list[str] = []
    for name in methods:
        for run in policy_runs(METHODS[name], remote):
            if run not in runs:
                runs.append(run)
    return runs


# -- data and run folders --------------------------------------------------------------------------
def ensure_data(config: GeneralizationConfig) -> DataInfo:
    """``--demos`` cube demonstrations at ``--data``, collecting the missing ones."""
    return demos.ensure_data(
        Path(config.data),
        TRAIN_TASK,
        config.demos,
        image_size=config.training.image_size,
        no_collect=config.no_collect,
    )


def train_config(run: str, config: GeneralizationConfig, data: DataInfo, seed: int = 0) -> PolicyTrainConfig:
    """The ``homer train`` config of run folder ``run`` for training seed ``seed``."""
    policy, options = RUNS[run]
    return training.train_config(
        policy,
        options,
        data=data,
        out=Path(config.runs) / (run + training.seed_suffix(seed)),
        preset=config.preset,
        demos=config.demos,
        training=config.training,
        seed=seed,
    )


def runs_on_prompted_points(config: GeneralizationConfig, data: DataInfo, runs: Sequence[str]) -> list[str]:
    """The runs whose keypose config trains on the dataset's prompted points."""
    models = {run: build_configs(train_config(run, config, data))[0] for run in runs}
    return [run for run, model in models.items() if isinstance(model, KeyposeConfig) and model.cond_point_prompted]


def ensure_runs(
    config: GeneralizationConfig, data: DataInfo, runs: Sequence[str], seed: int = 0
) -> dict[str, dict[str, Any]]:
    """Train, resume or reuse each run folder of training seed ``seed`` (folders ``<run>_seed<k>``
    for k > 0); returns ``{run: {path, step, sha256, ...}}``.

    A run folder's identity, which ``benchmark_run.json`` records, is its train config
    (``train_identity``), the dataset and its seeds, and the prompted points' backend."""
    prompted = runs_on_prompted_points(config, data, runs)
    backend = demos.ensure_prompted_points(data, config.keypoint_backend, config.services) if prompted else None
    out: dict[str, dict[str, Any]] = {}
    for run in runs:
        train = train_config(run, config, data, seed)
        stamp = training.run_stamp(train, data)
        if run in prompted:
            stamp["prompted_points"] = backend
        out[run] = training.ensure_run(train, stamp, config.reuse)
    return out
