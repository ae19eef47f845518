"""The benchmarks' shared stages: demonstrations collected where missing, annotated with a keypoint
backend's points where a run trains on them, and each run folder trained, resumed or reused
(``benchmark_run.json`` records what it was trained with), each stage timed by :class:`Stages`.
``homer benchmark generalization`` and ``homer benchmark paper`` both build on these.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import grpc
from homer.clients.evaluation.salient import local_keypoint_locator
from homer.clients.keypoints.annotate import ANNOTATION_GROUP, annotate_dataset, server_locator, summary
from homer.clients.sim.collect import CollectConfig, collect
from homer.clients.sim.tasks import EVALUATION_SEED_START
from homer_client.channel import token_or_env
from homer_client.keypoints import KeypointClient

from homer.config_cli import config_key, option, whole_number
from homer_policy.checkpoint import CONFIG_FILE, MODEL_FILE, read_config
from homer_policy.config import TrainConfig, config_from_json
from homer_policy.data.readers import PROMPTED_POINT_KEY
from homer_policy.data.store import DatasetError, open_dataset
from homer_policy.train.cli import DenseTrainConfig, KeyposeTrainConfig, TrainRunConfig, build_configs
from homer_policy.train.cli import train as train_policy

if TYPE_CHECKING:
    from homer.clients.benchmark.settings import ServicesConfig

_LOGGER = logging.getLogger(__name__)

STAMP_FILE = "benchmark_run.json"
Control = Literal["whole_body", "base_arm"]  # the demonstrations' control (``homer collect --control``)
PolicyTrainConfig = KeyposeTrainConfig | DenseTrainConfig


class BenchmarkError(Exception):
    """Input or on-disk state the user has to change (exit code 2)."""


_positive = whole_number(1)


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


def add_reuse_flags(parser: argparse.ArgumentParser, retrain_help: str) -> None:
    """The --reuse/--retrain pair on a config's ``reuse`` field (config_cli has no form for a pair)."""
    reuse = parser.add_mutually_exclusive_group()
    reuse.add_argument(
        "--reuse",
        dest="reuse",
        action="store_true",
        default=True,
        help="reuse runs and cells of equal settings (default)",
    )
    reuse.add_argument("--retrain", dest="reuse", action="store_false", help=retrain_help)


def check_seed_start(seed_start: int | None) -> None:
    """``--seed-start`` must lie in the held-out evaluation range (lower seeds are the training scenes)."""
    if seed_start is not None and seed_start < EVALUATION_SEED_START:
        raise BenchmarkError(
            f"--seed-start {seed_start} is below the held-out evaluation seeds (>= {EVALUATION_SEED_START}); "
            "lower seeds are the training scenes"
        )


def check_training(training: TrainingConfig) -> None:
    if training.train_workers is not None and training.train_workers < 0:
        raise BenchmarkError(f"--train-workers must be >= 0, got {training.train_workers}")


# -- stages ---------------------------------------------------------------------------------------
@dataclass
class Stage:
    name: str
    outcome: str = "done"
    seconds: float = 0.0


class Stages:
    """Each stage's name, outcome and wall time: logged as it ends, summarised at the end."""

    def __init__(self, command: str) -> None:
        self.command = command  # "homer benchmark paper"
        self.done: list[Stage] = []

    @contextmanager
    def stage(self, name: str) -> Iterator[Stage]:
        stage, start = Stage(name), time.monotonic()
        yield stage
        stage.seconds = time.monotonic() - start
        self.done.append(stage)
        _LOGGER.info("%s: %s: %s in %.1f s", self.command, name, stage.outcome, stage.seconds)

    def summary(self) -> str:
        total = sum(s.seconds for s in self.done)
        lines = [f"{self.command}: {len(self.done)} stage(s) in {total:.1f} s"]
        return "\n".join(lines + [f"  {s.name}: {s.outcome}, {s.seconds:.1f} s" for s in self.done])


# -- 1. data ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DataInfo:
    path: Path
    episodes: int  # complete episodes in the store (training uses the first ``demos``)
    image_size: int
    seeds: list[int]


def _open_demos(path: Path, demos: int, task: str, control: str) -> Any:
    """The dataset at ``path`` (None if absent), checked to start with ``demos`` episodes of ``task``
    recorded with ``control``."""
    if not path.exists():
        return None
    try:
        dataset = open_dataset(path)
        for episode in list(dataset)[:demos]:
            if episode.task != task:
                raise BenchmarkError(
                    f"--data {path}: episode {episode.name} is a {episode.task!r} demonstration; this folder is for "
                    f"{task!r} demonstrations only (choose another --data)"
                )
            if episode.control() != control:
                raise BenchmarkError(
                    f"--data {path}: episode {episode.name} is a {episode.control()} demonstration; this folder is "
                    f"for {control} demonstrations only (choose another --data)"
                )
    except DatasetError as exc:
        raise BenchmarkError(f"--data {path}: {exc}") from None
    return dataset


def ensure_data(
    path: Path, task: str, demos: int, *, image_size: int, no_collect: bool, control: Control = "whole_body"
) -> DataInfo:
    """``demos`` demonstrations of ``task`` at ``path``, collecting the missing ones from scene seed 0
    up (``homer collect`` skips the seeds the store holds); ``control`` is the expert's control."""
    dataset = _open_demos(path, demos, task, control)
    have = len(dataset) if dataset is not None else 0
    if have < demos:
        flag = f" --control {control}" if control != "whole_body" else ""
        if no_collect:
            raise BenchmarkError(
                f"--data {path} holds {have} demonstrations, {demos} needed, and --no-collect forbids collecting "
                f"(run `homer collect --task {task}{flag} --episodes {demos} --seed-start 0 --out {path}` "
                "or drop --no-collect)"
            )
        collection = CollectConfig(
            task=task, out=path, episodes=demos, seed_start=0, image_size=image_size, control=control
        )
        if dataset is not None:  # more of the same: the store's image size and cloud size
            collection = replace(
                collection, image_size=int(dataset.meta.image_size[0]), num_points=int(dataset.meta.num_points)
            )
        code = collect(collection)
        dataset = _open_demos(path, demos, task, control)
        if code != 0 or dataset is None or len(dataset) < demos:
            raise RuntimeError(f"collecting {demos - have} {task} demonstrations into {path} failed (exit code {code})")
    assert dataset is not None
    return DataInfo(path, len(dataset), int(dataset.meta.image_size[0]), [e.seed for e in list(dataset)[:demos]])


# -- 2. training -----------------------------------------------------------------------------------
def seed_suffix(seed: int) -> str:
    """A run folder's suffix for training seed ``seed``: none for seed 0, ``_seed<k>`` otherwise."""
    return f"_seed{seed}" if seed else ""


def train_config(
    policy: str,
    options: dict[str, Any],
    *,
    data: DataInfo,
    out: Path,
    preset: str,
    demos: int,
    training: TrainingConfig,
    seed: int = 0,
    steps: int | None = None,
) -> PolicyTrainConfig:
    """The ``homer train`` config of one run folder: what defines its weights (data, preset, the
    first ``demos`` episodes, steps, batch size, seed, the run's ``options``) and how this machine
    runs it. ``steps`` overrides ``--steps``; both unset: the preset's."""
    run_config = TrainRunConfig(
        data=data.path,
        out=out,
        preset=preset,
        episodes=tuple(range(demos)),
        steps=steps if steps is not None else training.steps,
        batch_size=training.train_batch_size,
        threads=training.threads,
        num_workers=training.train_workers,
        resume=False,
        seed=seed,
    )
    cls = KeyposeTrainConfig if policy == "keypose" else DenseTrainConfig
    return cls(run=run_config, **options)


def samples_seen(train: PolicyTrainConfig) -> int:
    """Training samples a run sees: its steps times its batch size (the preset's where unset)."""
    schedule = build_configs(train)[1]
    return schedule.steps * schedule.batch_size


# How a run is executed, not what it learns: left out of its identity.
_EXECUTION_FIELDS = ("threads", "num_workers", "resume", "progress")


def train_identity(train: KeyposeTrainConfig | DenseTrainConfig) -> dict[str, Any]:
    """The train config as ``benchmark_run.json`` records it, without the execution fields."""
    key = config_key(train)
    key["policy"] = "keypose" if isinstance(train, KeyposeTrainConfig) else "dense"
    for name in _EXECUTION_FIELDS:
        key["run"].pop(name)
    return key


def json_equal(a: Any, b: Any) -> bool:
    return json.loads(json.dumps(a)) == json.loads(json.dumps(b))


def run_state(run_dir: Path, stamp: dict[str, Any], train: KeyposeTrainConfig | DenseTrainConfig) -> tuple[str, str]:
    """(``"reuse"`` | ``"resume"`` | ``"train"`` | ``"other"``, why) for a run folder."""
    from homer_policy.train.loop import latest_checkpoint  # torch and accelerate: where a run is checked

    if not run_dir.exists() or not any(run_dir.iterdir()):
        return "train", "no run yet"
    if not (run_dir / STAMP_FILE).is_file():
        return "other", f"{run_dir} holds files but no {STAMP_FILE}: it was not made by this benchmark"
    saved = json.loads((run_dir / STAMP_FILE).read_text())
    if "train_argv" in saved:
        return "other", f"{run_dir}'s {STAMP_FILE} records homer train arguments (homer before 0.2.0), not its config"
    if not json_equal(saved, stamp):
        changed = sorted(k for k in set(saved) | set(stamp) if not json_equal(saved.get(k), stamp.get(k)))
        detail = "; ".join(f"{k}: {json.dumps(saved.get(k))} then, {json.dumps(stamp.get(k))} now" for k in changed)
        return "other", f"{run_dir} was trained with other settings ({detail})"
    model_cfg, train_cfg = build_configs(train)
    if (run_dir / CONFIG_FILE).is_file():
        meta = read_config(run_dir)
        # Compared as configs, not as JSON: a field added to the code since (at its default,
        # which is the behaviour before it existed) does not make a finished run "other".
        if meta.get("preset") != train.run.preset or _stored_config(type(model_cfg), meta["model_config"]) != model_cfg:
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


def ensure_prompted_points(data: DataInfo, backend: str, services: ServicesConfig) -> str:
    """Annotate ``data`` with ``backend``'s points unless it already is; the backend."""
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
    _LOGGER.info("homer benchmark: annotating %s with the %r keypoint backend (%s)", data.path, backend, where)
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
    _LOGGER.info("homer benchmark: prompted points %s", json.dumps(summary(results)))
    return backend


def run_stamp(train: PolicyTrainConfig, data: DataInfo) -> dict[str, Any]:
    """What ``benchmark_run.json`` records of a run: its train config, the dataset and its seeds."""
    return {"train": train_identity(train), "data": str(data.path.resolve()), "seeds": data.seeds}


def ensure_run(train: PolicyTrainConfig, stamp: dict[str, Any], reuse: bool) -> dict[str, Any]:
    """Train, resume or reuse the run folder ``train.run.out`` (``reuse`` False: train it again);
    returns :func:`run_record` with ``state``, what was done."""
    run_dir = Path(train.run.out)
    state, why = run_state(run_dir, stamp, train)
    if not reuse and state != "train":
        if run_dir.exists() and not _looks_like_run(run_dir):
            raise BenchmarkError(f"--retrain: {run_dir} does not look like a training run; refusing to delete it")
        shutil.rmtree(run_dir, ignore_errors=False)
        state, why = "train", "--retrain"
    if state == "other":
        raise BenchmarkError(f"{why}; pass --retrain to replace it, or choose another --runs")
    _LOGGER.info("homer benchmark: %s: %s (%s)", run_dir, state, why)
    if state in ("train", "resume"):
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / STAMP_FILE).write_text(json.dumps(stamp, indent=2) + "\n")
        code = train_policy(replace(train, run=replace(train.run, resume=state == "resume")))
        if code != 0:
            raise RuntimeError(f"training {run_dir} failed with exit code {code}")
    return {**run_record(run_dir), "state": state}


def run_record(run_dir: Path) -> dict[str, Any]:
    """Identity of a finished run folder: its step, preset, the SHA-256 of its weights and the
    training samples it saw (steps times batch size)."""
    meta = read_config(run_dir)
    digest = hashlib.sha256((run_dir / MODEL_FILE).read_bytes()).hexdigest()
    return {
        "path": str(run_dir),
        "step": int(meta["step"]),
        "preset": meta.get("preset", ""),
        "sha256": digest,
        "samples_seen": int(meta["step"]) * int(meta["train_config"]["batch_size"]),
    }


def load_results(path: Path, benchmark: str) -> dict[str, Any]:
    """The results document of ``benchmark`` at ``path`` ({} if none); ``BenchmarkError`` if it is
    not valid JSON or another benchmark's."""
    if not path.is_file():
        return {}
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BenchmarkError(f"{path} is not valid JSON ({exc}); delete it or pass --retrain") from None
    if document.get("benchmark") != benchmark:
        raise BenchmarkError(f"{path} is not a {benchmark} benchmark result; choose another --out")
    return document


def write_json(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` atomically (a crash never leaves half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(document, indent=2) + "\n")
    os.replace(tmp, path)
