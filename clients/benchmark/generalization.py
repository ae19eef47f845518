"""``homer benchmark generalization``: the paper's Cube generalization table, end to end.

DP (WBC), HoMeR, HoMeR-Cond-NoAugs and HoMeR-Cond, all trained on the same scripted ``cube``
demonstrations, evaluated on four Cube variants: collect what is missing, annotate prompted
points, train or reuse each run folder, evaluate every (method, variant) cell that is not cached
with equal settings, and write the report. The pipeline and its caches: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import shutil
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

import grpc
from homer.clients.benchmark.report import Table, bar_chart, markdown
from homer.clients.evaluate import EvalConfig, evaluate, local_keypoint_locator
from homer.clients.keypoints.annotate import ANNOTATION_GROUP, annotate_dataset, server_locator, summary
from homer.clients.remote import RemoteConfig
from homer.clients.sim.collect import CollectConfig, collect
from homer.clients.sim.tasks import EVALUATION_SEED_START, make_task
from homer.services.launcher import service_process
from homer_client.channel import token_or_env
from homer_client.keypoints import KeypointClient
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, config_key, option, whole_number
from homer_policy.agent import AgentConfig
from homer_policy.checkpoint import CONFIG_FILE, MODEL_FILE, read_config
from homer_policy.config import PRESETS, KeyposeConfig, TrainConfig, config_from_json
from homer_policy.data.readers import PROMPTED_POINT_KEY
from homer_policy.data.store import DatasetError, open_dataset
from homer_policy.train import cli as train_cli
from homer_policy.train.cli import build_configs

PAPER_EPISODES = 20
STAMP_FILE = "benchmark_run.json"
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
RUNS: dict[str, tuple[str, ...]] = {
    "dense": ("dense",),
    "dense_all_steps": ("dense", "--all-steps"),
    "keypose": ("keypose",),
    "keypose_cond_noaugs": ("keypose", "--cond", "--no-augs"),
    "keypose_cond": ("keypose", "--cond"),
}


class BenchmarkError(Exception):
    """Input or on-disk state the user has to change (exit code 2)."""


# -- configuration ---------------------------------------------------------------------------------
def _names(kind: str, table: dict[str, Any]) -> Callable[[str], tuple[str, ...]]:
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


_positive = whole_number(1)
PresetName = Literal[PRESETS]  # type: ignore[valid-type]


@dataclass(frozen=True)
class TrainingConfig:
    """small runs (quick checks; unset: the preset's)"""

    steps: int | None = field(default=None, metadata=option(parse=_positive, metavar="N"))
    """training steps of every policy"""
    train_batch_size: int | None = field(default=None, metadata=option(parse=_positive, metavar="N"))
    """training batch size"""
    train_workers: int | None = field(default=None, metadata=option(metavar="N"))
    """DataLoader workers while training"""
    threads: int = field(default=0, metadata=option(metavar="N"))
    """torch CPU threads for training; 0: torch's choice"""
    image_size: int = field(default=128, metadata=option(parse=_positive, metavar="PX"))
    """image side of newly collected data, px"""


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
    demos: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """cube demonstrations to train on"""
    episodes: int = field(default=20, metadata=option(parse=_positive, metavar="N"))
    """evaluation episodes per (method, variant) cell"""
    preset: PresetName = "cpu"
    """model and training sizes of every policy"""
    methods: tuple[str, ...] = field(
        default=tuple(METHODS), metadata=option(parse=_names("method", METHODS), metavar="A,B")
    )
    """methods to run"""
    variants: tuple[str, ...] = field(
        default=tuple(VARIANTS), metadata=option(parse=_names("variant", VARIANTS), metavar="A,B")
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
    agent: AgentConfig = field(default_factory=AgentConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    services: ServicesConfig = field(default_factory=ServicesConfig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options: :class:`GeneralizationConfig`'s, and the --reuse/--retrain pair."""
    add_config_arguments(parser, GeneralizationConfig)
    reuse = parser.add_mutually_exclusive_group()  # a pair of flags on one field: config_cli has no form for it
    reuse.add_argument(
        "--reuse",
        dest="reuse",
        action="store_true",
        default=True,
        help="reuse runs and cells of equal settings (default)",
    )
    reuse.add_argument(
        "--retrain", dest="reuse", action="store_false", help="delete the run folders and cells, then do all again"
    )


def config_from_namespace(args: argparse.Namespace) -> GeneralizationConfig:
    """The config of parsed ``homer benchmark generalization`` arguments."""
    return config_from_args(GeneralizationConfig, args, reuse=args.reuse)


def check_config(config: GeneralizationConfig) -> None:
    if config.seed_start is not None and config.seed_start < EVALUATION_SEED_START:
        raise BenchmarkError(
            f"--seed-start {config.seed_start} is below the held-out evaluation seeds (>= {EVALUATION_SEED_START}); "
            "lower seeds are the training scenes"
        )
    if config.training.train_workers is not None and config.training.train_workers < 0:
        raise BenchmarkError(f"--train-workers must be >= 0, got {config.training.train_workers}")
    if config.services.timeout_s <= 0:
        raise BenchmarkError(f"--timeout-s must be positive, got {config.services.timeout_s}")


# -- 1. data ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DataInfo:
    path: Path
    episodes: int  # complete episodes in the store (training uses the first ``demos``)
    image_size: int
    seeds: list[int]


def _open_demos(path: Path, demos: int) -> Any:
    """The dataset at ``path`` (None if absent), checked to start with ``demos`` cube episodes."""
    if not path.exists():
        return None
    try:
        dataset = open_dataset(path)
    except DatasetError as exc:
        raise BenchmarkError(f"--data {path}: {exc}") from None
    for episode in list(dataset)[:demos]:
        if episode.task != TRAIN_TASK:
            raise BenchmarkError(
                f"--data {path}: episode {episode.name} is a {episode.task!r} demonstration; the benchmark trains on "
                f"{TRAIN_TASK!r} demonstrations only (choose another --data)"
            )
    return dataset


def ensure_data(config: GeneralizationConfig) -> DataInfo:
    """``--demos`` cube demonstrations at ``--data``, collecting the missing ones."""
    path = Path(config.data)
    dataset = _open_demos(path, config.demos)
    have = len(dataset) if dataset is not None else 0
    next_seed = max(e.seed for e in dataset) + 1 if have else 0
    if have < config.demos:
        if config.no_collect:
            raise BenchmarkError(
                f"--data {path} holds {have} demonstrations, {config.demos} needed, and --no-collect forbids collecting "
                f"(run `homer collect --task {TRAIN_TASK} --episodes {config.demos - have} --seed-start {next_seed} --out {path}` "
                "or drop --no-collect)"
            )
        collection = CollectConfig(
            task=TRAIN_TASK,
            out=path,
            episodes=config.demos - have,
            seed_start=next_seed,
            image_size=config.training.image_size,
        )
        if dataset is not None:  # more of the same: the store's image size and cloud size
            collection = replace(
                collection, image_size=int(dataset.meta.image_size[0]), num_points=int(dataset.meta.num_points)
            )
        code = collect(collection)
        dataset = _open_demos(path, config.demos)
        if code != 0 or dataset is None or len(dataset) < config.demos:
            raise RuntimeError(
                f"collecting {config.demos - have} cube demonstrations into {path} failed (exit code {code})"
            )
    assert dataset is not None
    return DataInfo(
        path, len(dataset), int(dataset.meta.image_size[0]), [e.seed for e in list(dataset)[: config.demos]]
    )


# -- 2. training -----------------------------------------------------------------------------------
def _train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="homer")
    train_cli.register(parser.add_subparsers(dest="command"))
    return parser


def train_argv(run: str, config: GeneralizationConfig, data: DataInfo) -> list[str]:
    """The ``homer train`` arguments of run folder ``run`` (what defines its weights)."""
    argv = [
        "train",
        *RUNS[run],
        "--data",
        str(data.path),
        "--out",
        str(Path(config.runs) / run),
        "--preset",
        config.preset,
        "--episodes",
        f"0-{config.demos - 1}",
    ]
    if config.training.steps is not None:
        argv += ["--steps", str(config.training.steps)]
    if config.training.train_batch_size is not None:
        argv += ["--batch-size", str(config.training.train_batch_size)]
    return argv


def _json_equal(a: Any, b: Any) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


def run_state(run_dir: Path, stamp: dict[str, Any], train_args: argparse.Namespace) -> tuple[str, str]:
    """(``"reuse"`` | ``"resume"`` | ``"train"`` | ``"other"``, why) for a run folder."""
    from homer_policy.train.loop import latest_checkpoint  # torch and accelerate: where a run is checked

    if not run_dir.exists() or not any(run_dir.iterdir()):
        return "train", "no run yet"
    if not (run_dir / STAMP_FILE).is_file():
        return "other", f"{run_dir} holds files but no {STAMP_FILE}: it was not made by this benchmark"
    saved = json.loads((run_dir / STAMP_FILE).read_text())
    if not _json_equal(saved, stamp):
        changed = sorted(k for k in set(saved) | set(stamp) if not _json_equal(saved.get(k), stamp.get(k)))
        detail = "; ".join(f"{k}: {json.dumps(saved.get(k))} then, {json.dumps(stamp.get(k))} now" for k in changed)
        return "other", f"{run_dir} was trained with other settings ({detail})"
    model_cfg, train_cfg = build_configs(train_args)
    if (run_dir / CONFIG_FILE).is_file():
        meta = read_config(run_dir)
        # Compared as configs, not as JSON: a field added to the code since (at its default,
        # which is the behaviour before it existed) does not make a finished run "other".
        if (
            meta.get("preset") != train_args.preset
            or _stored_config(type(model_cfg), meta["model_config"]) != model_cfg
        ):
            return "other", f"{run_dir}'s checkpoint has another preset or model configuration than the code's now"
        changed = _changed_training(meta["train_config"], train_cfg)
        if changed:
            return "other", f"{run_dir} was trained with other settings than the preset's now ({', '.join(changed)})"
        if int(meta["step"]) >= train_cfg.steps:
            return "reuse", f"finished at step {meta['step']}"
    if latest_checkpoint(run_dir) is not None:
        return "resume", "interrupted"
    return "train", "interrupted before its first checkpoint"


def _changed_training(saved_json: dict[str, Any], now: Any) -> list[str]:
    """Train-config fields (a preset's step count, precision, layout...) in which a checkpoint's
    run differs from the code's now; how it was executed (threads, workers, logging) does not count."""
    from homer_policy.train.loop import RESUMABLE_CHANGES  # torch and accelerate: where a run is checked

    saved = _stored_config(TrainConfig, saved_json)
    if saved is None:
        return ["a field the code no longer has"]
    execution = RESUMABLE_CHANGES - {"steps"}
    return [
        f.name
        for f in fields(TrainConfig)
        if f.name not in execution and getattr(saved, f.name) != getattr(now, f.name)
    ]


def _stored_config(cls: type, values: dict[str, Any]) -> Any:
    """The checkpoint's model config, or None if the code no longer has one of its fields."""
    try:
        return config_from_json(cls, values)
    except (TypeError, ValueError):
        return None


def _looks_like_run(run_dir: Path) -> bool:
    return any((run_dir / name).exists() for name in (STAMP_FILE, "config.json", "checkpoints", "metrics.jsonl"))


def runs_on_prompted_points(
    parser: argparse.ArgumentParser, config: GeneralizationConfig, data: DataInfo, runs: Sequence[str]
) -> list[str]:
    """The runs whose keypose config trains on the dataset's prompted points."""
    configs = {run: build_configs(parser.parse_args(train_argv(run, config, data)))[0] for run in runs}
    return [run for run, cfg in configs.items() if isinstance(cfg, KeyposeConfig) and cfg.cond_point_prompted]


def ensure_prompted_points(config: GeneralizationConfig, data: DataInfo) -> str:
    """Annotate ``--data`` with ``--keypoint-backend``'s points unless it already is; the backend."""
    backend = config.keypoint_backend
    services = config.services
    episodes = list(open_dataset(data.path))
    have = {
        ep.group_attrs(ANNOTATION_GROUP).get("backend") if ep.get(PROMPTED_POINT_KEY) is not None else None
        for ep in episodes
    }
    if have == {backend}:
        return backend
    others = sorted(b for b in have if b not in (None, backend))
    if others:
        raise BenchmarkError(
            f"--data {data.path} has prompted points from the {others[0]!r} keypoint backend, and the cells use "
            f"{backend!r}; run `homer keypoints annotate --data {data.path} --backend {backend} --overwrite`"
        )
    where = f"the keypoint server at {services.keypoints}" if services.remote else "in-process"
    print(f"homer benchmark: annotating {data.path} with the {backend!r} keypoint backend ({where})", file=sys.stderr)
    client = None
    try:
        if services.remote:  # the cells' own keypoint server (MolMo's weights need not be here)
            client = KeypointClient(
                services.keypoints,
                token=token_or_env(services.token),
                timeout_s=max(services.timeout_s, KeypointClient.default_timeout_s),
            )
            results = annotate_dataset(
                str(data.path), server_locator(client, backend), backend, server=services.keypoints, overwrite=True
            )
        else:
            results = annotate_dataset(str(data.path), local_keypoint_locator(backend), backend, overwrite=True)
    except (DatasetError, grpc.RpcError) as exc:
        raise BenchmarkError(
            f"annotating --data {data.path} with the {backend!r} keypoint backend ({where}): {exc}"
        ) from None
    finally:
        if client is not None:
            client.close()
    print(f"homer benchmark: prompted points {json.dumps(summary(results))}", file=sys.stderr)
    return backend


def ensure_runs(config: GeneralizationConfig, data: DataInfo, runs: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Train, resume or reuse each run folder; returns ``{run: {path, step, fingerprint, ...}}``.

    Each run trains through ``homer train``'s command line: its arguments (``train_argv``) are
    the identity ``benchmark_run.json`` records, so run folders trained before stay reusable."""
    parser = _train_parser()
    prompted = runs_on_prompted_points(parser, config, data, runs)
    backend = ensure_prompted_points(config, data) if prompted else None
    out: dict[str, dict[str, Any]] = {}
    for run in runs:
        run_dir = Path(config.runs) / run
        argv = train_argv(run, config, data)
        stamp = {"train_argv": argv[1:], "data": str(data.path.resolve()), "seeds": data.seeds}
        if run in prompted:
            stamp["prompted_points"] = backend
        execution = [
            "--threads",
            str(config.training.threads),
            *(
                ["--num-workers", str(config.training.train_workers)]
                if config.training.train_workers is not None
                else []
            ),
        ]
        train_args = parser.parse_args(argv + execution)
        state, why = run_state(run_dir, stamp, train_args)
        if not config.reuse and state != "train":
            if run_dir.exists() and not _looks_like_run(run_dir):
                raise BenchmarkError(f"--retrain: {run_dir} does not look like a training run; refusing to delete it")
            shutil.rmtree(run_dir, ignore_errors=False)
            state, why = "train", "--retrain"
        if state == "other":
            raise BenchmarkError(f"{why}; pass --retrain to replace it, or choose another --runs")
        print(f"homer benchmark: {run}: {state} ({why})", file=sys.stderr)
        if state in ("train", "resume"):
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / STAMP_FILE).write_text(json.dumps(stamp, indent=2) + "\n")
            train_args = parser.parse_args(argv + execution + (["--resume"] if state == "resume" else []))
            code = train_args.func(train_args)
            if code != 0:
                raise RuntimeError(f"homer {' '.join(argv)} failed with exit code {code}")
        out[run] = run_record(run_dir)
    return out


def run_record(run_dir: Path) -> dict[str, Any]:
    """Identity of a finished run folder: its step, preset and the SHA-256 of its weights."""
    meta = read_config(run_dir)
    digest = hashlib.sha256((run_dir / MODEL_FILE).read_bytes()).hexdigest()
    return {"path": str(run_dir), "step": int(meta["step"]), "preset": meta.get("preset", ""), "sha256": digest}


def runs_needed(methods: Sequence[str], remote: bool) -> list[str]:
    runs: list[str] = []
    for name in methods:
        for run in _policy_runs(METHODS[name], remote):
            if run not in runs:
                runs.append(run)
    return runs


# -- 3. evaluation ---------------------------------------------------------------------------------
def cell_name(method: str, variant: str) -> str:
    return f"{method}/{variant}"


def _policy_runs(method: Method, remote: bool) -> list[str]:
    # the policy server needs a keypose checkpoint even for DP (WBC), which never asks it
    keypose = method.keypose_run or (METHODS["homer"].keypose_run if remote else None)
    return [r for r in (keypose, method.dense_run) if r is not None]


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
        agent=config.agent,
        remote=remote,
    )


# Where a cell's services are, its secret and how long it waits for them do not change its episodes.
_CONNECTION_FIELDS = ("wbc", "policy_server", "keypoints", "token", "timeout_s", "retry_deadline_s")


def cell_key(method: str, variant: str, cell: EvalConfig, runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """What a cell's episodes depend on; a cached cell is reused only when its key is equal.

    The cell's evaluation config (every agent option included) without the connection details,
    its checkpoints by the SHA-256 of their weights, and, in-process, torch's thread count: it
    rounds the policies' arithmetic differently, and close episodes go the other way."""
    import torch  # the policy extra; `homer --help` stays without it

    settings = config_key(cell)
    del settings["keypose"], settings["dense"]  # the checkpoints count by their weights, below
    for name in _CONNECTION_FIELDS:
        del settings["remote"][name]
    remote = cell.remote.remote
    return {
        "method": method,
        "variant": variant,
        "eval": settings,
        "checkpoints": {run: runs[run]["sha256"] for run in _policy_runs(METHODS[method], remote)},
        "inference_threads": 0 if remote else torch.get_num_threads(),
    }


@contextmanager
def policy_server(
    method: Method, config: GeneralizationConfig, runs: dict[str, dict[str, Any]]
) -> Iterator[str | None]:
    """A ``homer policy serve`` for ``method``'s checkpoints with ``--remote``; None in-process."""
    if not config.services.remote:
        yield None
        return
    keypose, dense = _policy_runs(method, remote=True)
    token = token_or_env(config.services.token)
    arguments = ["--keypose", runs[keypose]["path"], "--dense", runs[dense]["path"], "--device", "cpu"]
    with service_process("policy", arguments, token=token) as service:
        yield service.address


def load_results(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {}
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BenchmarkError(f"{path} is not valid JSON ({exc}); delete it or pass --retrain") from None
    if document.get("benchmark") != "generalization":
        raise BenchmarkError(f"{path} is not a generalization benchmark result; choose another --out")
    return document


def write_json(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` atomically (a crash never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2) + "\n")
    os.replace(tmp, path)


def run_cells(
    config: GeneralizationConfig,
    data: DataInfo,
    runs: dict[str, dict[str, Any]],
    document: dict[str, Any],
    results_path: Path,
) -> tuple[int, int]:
    """Evaluate every selected cell not cached with an equal key; returns (evaluated, reused)."""
    cells: dict[str, Any] = document.setdefault("cells", {})
    evaluated = reused = 0
    bar = tqdm(total=len(config.methods) * len(config.variants), desc="generalization", unit="cell", file=sys.stderr)
    for method_name in config.methods:
        method = METHODS[method_name]
        todo = []
        for variant_name in config.variants:
            variant = VARIANTS[variant_name]
            # the key does not depend on the policy server's address, so any stands in for it here
            key = cell_key(method_name, variant_name, cell_config(method, variant, config, data, runs, ""), runs)
            cached = cells.get(cell_name(method_name, variant_name))
            if config.reuse and cached is not None and _json_equal(cached.get("key"), key):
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
                cells[cell_name(method.name, variant.name)] = {
                    "key": key,
                    "method": method.name,
                    "variant": variant.name,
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
    successes = {m: {v: cells[cell_name(m, v)]["successes"] for v in config.variants} for m in config.methods}
    errors = {m: {v: cells[cell_name(m, v)]["errors"] for v in config.variants} for m in config.methods}
    paper = {m: dict(zip(VARIANTS, METHODS[m].paper)) for m in config.methods}
    notes = []
    crashed = [(m, v) for m in config.methods for v in config.variants if errors[m][v]]
    if crashed:
        m, v = crashed[0]
        first = next(r["error"] for r in cells[cell_name(m, v)]["results"] if r["error"])
        notes.append(
            f"{sum(errors[m][v] for m, v in crashed)} episode(s) crashed and count as failures "
            f"(first: {METHODS[m].label} on {VARIANTS[v].label}: `{first[:160]}`); see {RESULTS_FILE}."
        )
    return Table(methods, variants, config.episodes, successes, paper, PAPER_EPISODES, GOAL_METHOD, GOAL, errors, notes)


def describe(config: GeneralizationConfig, document: dict[str, Any]) -> str:
    settings = document["settings"]
    seed_start = settings["seed_start"]
    where = "through the services (`--remote`)" if config.services.remote else "in-process"
    point = (
        f"the `{config.keypoint_backend}` keypoint backend"
        if config.salient_point == "keypoints"
        else "the true object centre (oracle)"
    )
    return (
        f"{config.episodes} episode{'s' if config.episodes != 1 else ''} per cell on the held-out seeds {seed_start}..{seed_start + config.episodes - 1}"
        + (f", at most {config.max_steps} steps each" if config.max_steps else "")
        + f"; every policy trained with preset `{config.preset}` on {config.demos} scripted `cube` demonstrations "
        f"(green cube only) from `{config.data}`; evaluation {where}; the Cond methods' salient point from {point}, "
        'prompted with the task\'s object ("green cube", "red cube").'
    )


def run(config: GeneralizationConfig) -> int:
    try:
        check_config(config)
        out = Path(config.out)
        results_path = out / RESULTS_FILE
        document = load_results(results_path) if config.reuse else {}
        data = ensure_data(config)
        runs = ensure_runs(config, data, runs_needed(config.methods, config.services.remote))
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
        runs=runs,
        paper={
            "episodes": PAPER_EPISODES,
            "successes": {m.name: dict(zip(VARIANTS, m.paper)) for m in METHODS.values()},
        },
        goal={"method": GOAL_METHOD, "successes_of_20": GOAL},
    )
    document.setdefault("cells", {})
    evaluated, reused = run_cells(config, data, runs, document, results_path)
    table = build_table(config, document)
    document["goal"]["met"] = {v: table.goal_met(v) for v in config.variants}
    write_json(results_path, document)
    title = "HoMeR generalization on the Cube variants"
    text = markdown(table, title, describe(config, document))
    (out / TABLE_FILE).write_text(text)
    bar_chart(table, out / CHART_FILE, f"{title} ({config.episodes} episodes per cell, preset {config.preset})")
    print(text)
    print(
        f"homer benchmark generalization: {evaluated} cell(s) evaluated, {reused} reused; "
        f"wrote {out / TABLE_FILE}, {results_path}, {out / CHART_FILE}",
        file=sys.stderr,
    )
    return 0


def register_benchmark(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "generalization",
        help="train DP (WBC), HoMeR, HoMeR-Cond-NoAugs, HoMeR-Cond on cube demos and evaluate them on 4 Cube variants",
        description="Train four methods on scripted cube demonstrations and evaluate them on four Cube variants "
        "(the paper's generalization table).",
        usage="homer benchmark generalization [options]",
        formatter_class=HelpFormatter,
    )
    add_arguments(parser)
    parser.set_defaults(func=lambda args: run(config_from_namespace(args)))
