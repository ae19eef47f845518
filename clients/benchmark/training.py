"""The benchmarks' run folders: each method's ``homer train`` config (:func:`train_config`), and
each folder trained, resumed or reused (:func:`ensure_run`; ``benchmark_run.json`` records what it
was trained with, the settings that make its weights what they are).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from homer.clients.benchmark.demos import DataInfo
from homer.clients.benchmark.stages import BenchmarkError, json_equal

from homer.config_cli import config_key, option, whole_number
from homer_policy.checkpoint import CONFIG_FILE, MODEL_FILE, read_config
from homer_policy.config import TrainConfig, config_from_json
from homer_policy.train.cli import DenseTrainConfig, KeyposeTrainConfig, TrainRunConfig, build_configs
from homer_policy.train.cli import train as train_policy

_LOGGER = logging.getLogger(__name__)

STAMP_FILE = "benchmark_run.json"

PolicyTrainConfig = KeyposeTrainConfig | DenseTrainConfig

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


def check_training(training: TrainingConfig) -> None:
    if training.train_workers is not None and training.train_workers < 0:
        raise BenchmarkError(f"--train-workers must be >= 0, got {training.train_workers}")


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


def run_stamp(train: PolicyTrainConfig, data: DataInfo) -> dict[str, Any]:
    """What ``benchmark_run.json`` records of a run: its train config, the dataset, its seeds and
    the fingerprint of the demonstrations it trains on."""
    return {
        "train": train_identity(train),
        "data": str(data.path.resolve()),
        "seeds": data.seeds,
        "data_sha256": data.fingerprint,
    }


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
