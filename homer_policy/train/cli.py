"""``homer train keypose|dense``: train a policy on a dataset store.

The preset gives the model and training settings and the options override them. ``--resume``
continues from the newest checkpoint in ``--out`` with that checkpoint's settings (``--steps``
may extend the run); without it an ``--out`` that already holds checkpoints is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from homer_client.vocabulary import ControlForm, dense_action_dim

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.checkpoint import read_config
from homer_policy.config import (
    PRESETS,
    DenseConfig,
    KeyposeConfig,
    TrainConfig,
    config_from_json,
    dense_preset,
    keypose_preset,
    train_preset,
)
from homer_policy.data.readers import DenseSamples, KeyposeSamples
from homer_policy.data.store import DatasetError, episodes_control, open_dataset

_LOGGER = logging.getLogger(__name__)

PresetName = Literal[PRESETS]  # type: ignore[valid-type]


def parse_episodes(text: str) -> tuple[int, ...]:
    """'0-3,7' -> (0, 1, 2, 3, 7)."""
    episodes: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                first, last = (int(v) for v in part.split("-", 1))
                if last < first:
                    raise ValueError
                episodes.extend(range(first, last + 1))
            else:
                episodes.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"cannot read {part!r}; use e.g. '0-19' or '0,2,5'") from None
    return tuple(episodes)


@dataclass(frozen=True)
class TrainRunConfig:
    """Data, run directory and training (unset: the preset's)"""

    data: Path = field(metadata=option(metavar="DIR"))
    """dataset store directory (zarr, written by homer collect)"""
    out: Path = field(metadata=option(metavar="DIR"))
    """run directory for checkpoints and metrics.jsonl"""
    preset: PresetName = "cpu"
    """model and training sizes"""
    episodes: tuple[int, ...] | None = field(default=None, metadata=option(parse=parse_episodes, metavar="LIST"))
    """episodes to train on, e.g. '0-19' or '0,2,5' (default: all)"""
    steps: int | None = None
    """total optimisation steps"""
    batch_size: int | None = None
    """global batch size over all processes"""
    lr: float | None = None
    """base learning rate"""
    seed: int = 0
    """seed of initialisation, data order and augmentation"""
    threads: int = 0
    """torch CPU threads (0: torch's default)"""
    num_workers: int | None = None
    """DataLoader worker processes"""
    preload: bool | None = None
    """read all samples' images / point clouds into memory first"""
    checkpoint_every: int | None = None
    """steps between checkpoints"""
    mixed_precision: Literal["no", "fp16", "bf16"] | None = None
    """Accelerate mixed precision (the cpu dense preset: bf16 where the CPU has it natively)"""
    channels_last: bool | None = None
    """convolutions in channels-last memory layout"""
    resume: bool = False
    """continue from the newest checkpoint in --out"""
    progress: bool = True
    """show a progress bar"""


@dataclass(frozen=True)
class KeyposeTrainConfig:
    """``homer train keypose``: the point-cloud keypose Transformer (HoMeR / HoMeR-Cond)."""

    run: TrainRunConfig
    cond: bool = False
    """HoMeR-Cond: condition on a given salient point (docs/policies.md)"""
    augmentations: bool = field(default=True, metadata=option(flag="--augs"))
    """HoMeR-Cond's augmentations (--no-augs: HoMeR-Cond-NoAugs; spatial translation stays)"""
    num_points: int | None = None
    """points per cloud fed to the model (default: the preset's)"""
    prompted_points: bool | None = None
    """HoMeR-Cond: train on the points 'homer keypoints annotate' stored (default: the preset's)"""


@dataclass(frozen=True)
class DenseTrainConfig:
    """``homer train dense``: the Diffusion-Policy dense policy on RGB images."""

    run: TrainRunConfig
    cameras: tuple[str, ...] = ("base1", "base2", "wrist")
    """camera names, in order"""
    all_steps: bool = False
    """the DP (WBC) baseline: learn every step of the demonstrations, not only the dense segments"""


PolicyTrainConfig = KeyposeTrainConfig | DenseTrainConfig
_CONFIGS: dict[str, type[KeyposeTrainConfig] | type[DenseTrainConfig]] = {
    "keypose": KeyposeTrainConfig,
    "dense": DenseTrainConfig,
}
# policy -> (one-line help, description)
_HELP: dict[str, tuple[str, str]] = {
    "keypose": (
        "the point-cloud keypose Transformer (HoMeR / HoMeR-Cond)",
        "Train the point-cloud keypose Transformer (HoMeR, or HoMeR-Cond with --cond) on a dataset.",
    ),
    "dense": (
        "the Diffusion-Policy dense policy on RGB images",
        "Train the Diffusion-Policy dense policy on a dataset's RGB images.",
    ),
}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "train",
        help="train the keypose or the dense policy on a dataset",
        description="Train the keypose or the dense policy on a dataset store.",
        formatter_class=HelpFormatter,
    )
    policies = parser.add_subparsers(dest="policy", metavar="POLICY")
    policies.required = True
    for name, cls in _CONFIGS.items():
        help_line, description = _HELP[name]
        sub = policies.add_parser(
            name,
            help=help_line,
            description=description + " The preset's settings apply where an option is not given; "
            "--resume continues from the newest checkpoint in --out.",
            usage="%(prog)s --data DIR --out DIR [options]",
            formatter_class=HelpFormatter,
        )
        add_config_arguments(sub, cls)
        sub.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    return train(config_from_namespace(args))


def config_from_namespace(args: argparse.Namespace) -> PolicyTrainConfig:
    """The config of parsed ``homer train keypose|dense`` arguments."""
    return config_from_args(_CONFIGS[args.policy], args)


def build_configs(
    config: PolicyTrainConfig | argparse.Namespace,
) -> tuple[KeyposeConfig | DenseConfig, TrainConfig]:
    """Model and train configs from the preset and the options (parsed arguments are read as their config)."""
    if isinstance(config, argparse.Namespace):
        config = config_from_namespace(config)
    run = config.run
    model: KeyposeConfig | DenseConfig
    if isinstance(config, KeyposeTrainConfig):
        model = keypose_preset(run.preset, conditioned=config.cond, augmentations=config.augmentations)
        if config.num_points is not None:
            model = dataclasses.replace(model, num_points=config.num_points)
        if config.prompted_points is not None:
            model = dataclasses.replace(model, cond_point_prompted=config.prompted_points and model.conditioned)
        policy = "keypose"
    else:
        model = dense_preset(run.preset, tuple(config.cameras))
        if config.all_steps:
            model = dataclasses.replace(model, train_on_all_steps=True)
        policy = "dense"
    control = data_control(run.data, run.episodes)
    if control is not ControlForm.WHOLE_BODY:  # the demonstrations' action space decides the model's
        widths = {"action_dim": dense_action_dim(control)} if isinstance(model, DenseConfig) else {}
        model = dataclasses.replace(model, control=control.value, **widths)
    return model, _override_train(train_preset(run.preset, policy), run)


def data_control(data: Path, episodes: tuple[int, ...] | None) -> ControlForm:
    """The control form of the training episodes (whole-body where the dataset does not exist yet)."""
    if not Path(data).exists():
        return ControlForm.WHOLE_BODY
    dataset = open_dataset(data)
    chosen = range(len(dataset)) if episodes is None else [i for i in episodes if 0 <= i < len(dataset)]
    return episodes_control(dataset.episode(i) for i in chosen)


def _override_train(train: TrainConfig, run: TrainRunConfig) -> TrainConfig:
    overrides: dict[str, Any] = {"seed": run.seed, "num_threads": run.threads}
    for name, value in (
        ("steps", run.steps),
        ("batch_size", run.batch_size),
        ("lr", run.lr),
        ("num_workers", run.num_workers),
        ("preload_data", run.preload),
        ("checkpoint_every", run.checkpoint_every),
        ("mixed_precision", run.mixed_precision),
        ("channels_last", run.channels_last),
    ):
        if value is not None:
            overrides[name] = value
    return dataclasses.replace(train, **overrides)


def train(config: PolicyTrainConfig) -> int:
    """Train the policy ``config`` names; 0 when done, 2 on a missing or unannotated dataset or missing prompted points."""
    # torch: ``homer --help`` and the light commands import this module.
    from homer_policy.train import loop

    # The progress lines on stderr (a process that configured logging keeps its handlers).
    logging.basicConfig(format="%(message)s", stream=sys.stderr)
    logging.getLogger("homer_policy").setLevel(logging.INFO)
    run = config.run
    policy = "keypose" if isinstance(config, KeyposeTrainConfig) else "dense"
    if not run.data.exists():
        print(f"homer train: dataset {run.data} does not exist", file=sys.stderr)
        return 2
    model_cfg, train_cfg = build_configs(config)
    preset = run.preset
    checkpoint = loop.latest_checkpoint(run.out) if run.resume else None
    if run.resume and checkpoint is None:
        print(f"homer train: no checkpoint in {run.out}; starting from scratch", file=sys.stderr)
    if checkpoint is not None:
        meta = read_config(checkpoint)
        model_cfg = config_from_json(type(model_cfg), meta["model_config"])
        saved = config_from_json(TrainConfig, meta["train_config"])
        keep: dict[str, Any] = {
            "num_workers": train_cfg.num_workers,
            "num_threads": train_cfg.num_threads,
            "preload_data": train_cfg.preload_data,
        }
        if run.steps is not None:
            keep["steps"] = run.steps
        train_cfg = dataclasses.replace(saved, **keep)
        preset = str(meta.get("preset", preset))

    episodes = list(run.episodes) if run.episodes is not None else None
    try:  # refuses episodes not annotated for the policy (homer annotate)
        if isinstance(model_cfg, KeyposeConfig):
            dataset: Any = KeyposeSamples(
                run.data,
                episodes=episodes,
                temporal_augmentation=model_cfg.temporal_augmentation,
                preload=train_cfg.preload_data,
            )
        else:
            dataset = DenseSamples(
                run.data,
                episodes=episodes,
                cameras=model_cfg.cameras,
                horizon=model_cfg.horizon,
                all_steps=model_cfg.train_on_all_steps,
                preload=train_cfg.preload_data,
            )
    except DatasetError as exc:
        print(f"homer train: {exc}", file=sys.stderr)
        return 2
    if isinstance(model_cfg, KeyposeConfig):
        from homer_policy.keypose.training import KeyposeTraining  # torch, as above

        if model_cfg.conditioned and model_cfg.cond_point_prompted:
            share = dataset.prompted_fraction()
            if share == 0.0:
                print(
                    f"homer train: the {preset} HoMeR-Cond preset trains on the points a keypoint backend gives "
                    f"for the prompt, and {run.data} has none; run `homer keypoints annotate --data {run.data} "
                    "--backend color` first (or pass --no-prompted-points to condition on the annotated salient points)",
                    file=sys.stderr,
                )
                return 2
            _LOGGER.info("homer train keypose: %.0f%% of the samples have a prompted point", 100 * share)
        training: Any = KeyposeTraining.from_dataset(model_cfg, dataset)
    else:
        from homer_policy.dense.training import DenseTraining  # torch, as above

        training = DenseTraining.from_dataset(model_cfg, dataset)
    held = f", {dataset.preload_bytes() / 2**20:.0f} MiB preloaded" if train_cfg.preload_data else ""
    _LOGGER.info(
        "homer train %s: %d samples from %s%s, preset %s, %d steps",
        policy,
        len(dataset),
        run.data,
        held,
        preset,
        train_cfg.steps,
    )
    result = loop.train(
        training,
        dataset,
        train_cfg,
        run.out,
        preset=preset,
        dataset_path=str(run.data),
        resume=run.resume,
        progress=run.progress,
    )
    print(
        f"homer train {policy}: step {result.step}, {result.steps_per_s:.2f} steps/s, "
        f"{result.wall_s:.0f} s; checkpoint in {result.out_dir}"
    )
    return 0
