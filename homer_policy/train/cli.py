"""``homer train keypose|dense``: train a policy on a dataset store.

Examples::

    homer train keypose --data data/cube --preset cpu --out runs/cube/keypose
    homer keypoints annotate --data data/cube --backend color   # the points the cpu HoMeR-Cond trains on
    homer train keypose --data data/cube --preset cpu --out runs/cube/keypose-cond --cond
    homer train dense --data data/cube --preset cpu --out runs/cube/dense --steps 500
    accelerate launch -m homer.cli train dense --data data/cube --preset paper --out runs/dense

``--resume`` continues from the newest checkpoint in ``--out`` with that checkpoint's model
and training settings (``--steps`` may extend the run); without it an ``--out`` that already
holds checkpoints is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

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


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("train", help="train the keypose or the dense policy on a dataset")
    policies = parser.add_subparsers(dest="policy", metavar="POLICY")
    policies.required = True
    keypose = policies.add_parser("keypose", help="the point-cloud keypose Transformer (HoMeR / HoMeR-Cond)")
    _common(keypose)
    keypose.add_argument(
        "--cond",
        action="store_true",
        help="HoMeR-Cond: condition on a given salient point (in training the annotated one, or with "
        "the cpu preset the keypoint backend's point stored by 'homer keypoints annotate')",
    )
    keypose.add_argument(
        "--no-augs",
        action="store_true",
        help="HoMeR-Cond-NoAugs: turn off RGB dropout, distractor clusters and (cpu preset) the hue rotation "
        "and the conditioning point's prompted/surface point and noise; spatial translation stays",
    )
    keypose.add_argument("--num-points", type=int, help="points per cloud fed to the model (default: the preset's)")
    keypose.add_argument(
        "--prompted-points",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="HoMeR-Cond: condition training samples on the keypoint backend's points stored by "
        "'homer keypoints annotate' (default: the preset's; the cpu preset does)",
    )
    keypose.set_defaults(func=run)
    dense = policies.add_parser("dense", help="the Diffusion-Policy dense policy on RGB images")
    _common(dense)
    dense.add_argument("--cameras", nargs="+", help="camera names, in order (default: base1 base2 wrist)")
    dense.add_argument(
        "--all-steps",
        action="store_true",
        help="the DP (WBC) baseline: learn every step of the demonstrations, not only the dense segments",
    )
    dense.set_defaults(func=run)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="dataset store directory (zarr, written by homer collect)")
    parser.add_argument("--out", required=True, help="run directory for checkpoints and metrics.jsonl")
    parser.add_argument("--preset", choices=PRESETS, default="cpu", help="model and training sizes (default: cpu)")
    parser.add_argument("--episodes", help="episodes to train on, e.g. '0-19' or '0,2,5' (default: all)")
    parser.add_argument("--steps", type=int, help="total optimisation steps (default: the preset's)")
    parser.add_argument("--batch-size", type=int, help="global batch size over all processes (default: the preset's)")
    parser.add_argument("--lr", type=float, help="base learning rate (default: the preset's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of initialisation, data order and augmentation")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--num-workers", type=int, help="DataLoader worker processes (default: the preset's)")
    parser.add_argument(
        "--preload",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="read all samples' images / point clouds into memory first (default: the preset's)",
    )
    parser.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default: the preset's)")
    parser.add_argument(
        "--mixed-precision",
        choices=("no", "fp16", "bf16"),
        help="Accelerate mixed precision (default: the preset's; the cpu dense preset uses bf16 where the CPU has it natively)",
    )
    parser.add_argument(
        "--channels-last",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="convolutions in channels-last memory layout (default: the preset's)",
    )
    parser.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_episodes(text: str | None) -> list[int] | None:
    """'0-3,7' -> [0, 1, 2, 3, 7]; None -> None (all episodes)."""
    if text is None:
        return None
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
            raise SystemExit(f"--episodes: cannot read {part!r}; use e.g. '0-19' or '0,2,5'") from None
    return episodes


def build_configs(args: argparse.Namespace) -> tuple[KeyposeConfig | DenseConfig, TrainConfig]:
    """Model and train configs from the preset and the flags."""
    model: KeyposeConfig | DenseConfig
    if args.policy == "keypose":
        model = keypose_preset(args.preset, conditioned=args.cond, augmentations=not args.no_augs)
        if args.num_points is not None:
            model = dataclasses.replace(model, num_points=args.num_points)
        if args.prompted_points is not None:
            model = dataclasses.replace(model, cond_point_prompted=args.prompted_points and model.conditioned)
    else:
        model = dense_preset(args.preset, tuple(args.cameras) if args.cameras else ("base1", "base2", "wrist"))
        if args.all_steps:
            model = dataclasses.replace(model, train_on_all_steps=True)
    train = train_preset(args.preset, args.policy)
    return model, _override_train(train, args)


def _override_train(train: TrainConfig, args: argparse.Namespace) -> TrainConfig:
    overrides: dict[str, Any] = {"seed": args.seed, "num_threads": args.threads}
    for flag, name in (
        ("steps", "steps"),
        ("batch_size", "batch_size"),
        ("lr", "lr"),
        ("num_workers", "num_workers"),
        ("preload", "preload_data"),
        ("checkpoint_every", "checkpoint_every"),
        ("mixed_precision", "mixed_precision"),
        ("channels_last", "channels_last"),
    ):
        value = getattr(args, flag)
        if value is not None:
            overrides[name] = value
    return dataclasses.replace(train, **overrides)


def run(args: argparse.Namespace) -> int:
    from homer_policy.checkpoint import read_config
    from homer_policy.train.loop import latest_checkpoint, train

    data_path = Path(args.data)
    if not data_path.exists():
        print(f"homer train: dataset {data_path} does not exist", file=sys.stderr)
        return 2
    model_cfg, train_cfg = build_configs(args)
    preset = args.preset
    checkpoint = latest_checkpoint(args.out) if args.resume else None
    if args.resume and checkpoint is None:
        print(f"homer train: no checkpoint in {args.out}; starting from scratch", file=sys.stderr)
    if checkpoint is not None:
        meta = read_config(checkpoint)
        model_cfg = config_from_json(type(model_cfg), meta["model_config"])
        saved = config_from_json(TrainConfig, meta["train_config"])
        keep: dict[str, Any] = {
            "num_workers": train_cfg.num_workers,
            "num_threads": train_cfg.num_threads,
            "preload_data": train_cfg.preload_data,
        }
        if args.steps is not None:
            keep["steps"] = args.steps
        train_cfg = dataclasses.replace(saved, **keep)
        preset = str(meta.get("preset", preset))

    episodes = parse_episodes(args.episodes)
    if isinstance(model_cfg, KeyposeConfig):
        from homer_policy.data.readers import KeyposeSamples
        from homer_policy.keypose.task import KeyposeTask

        dataset: Any = KeyposeSamples(
            data_path,
            episodes=episodes,
            temporal_augmentation=model_cfg.temporal_augmentation,
            preload=train_cfg.preload_data,
        )
        if model_cfg.conditioned and model_cfg.cond_point_prompted:
            share = dataset.prompted_fraction()
            if share == 0.0:
                print(
                    f"homer train: the {preset} HoMeR-Cond preset trains on the points a keypoint backend gives "
                    f"for the prompt, and {data_path} has none; run `homer keypoints annotate --data {data_path} --backend color` "
                    "first (or pass --no-prompted-points to condition on the annotated salient points)",
                    file=sys.stderr,
                )
                return 2
            print(f"homer train keypose: {share:.0%} of the samples have a prompted point")
        task: Any = KeyposeTask.from_dataset(model_cfg, dataset)
    else:
        from homer_policy.data.readers import DenseSamples
        from homer_policy.dense.task import DenseTask

        dataset = DenseSamples(
            data_path,
            episodes=episodes,
            cameras=model_cfg.cameras,
            horizon=model_cfg.horizon,
            all_steps=model_cfg.train_on_all_steps,
            preload=train_cfg.preload_data,
        )
        task = DenseTask.from_dataset(model_cfg, dataset)
    held = f", {dataset.preload_bytes() / 2**20:.0f} MiB preloaded" if train_cfg.preload_data else ""
    print(
        f"homer train {args.policy}: {len(dataset)} samples from {data_path}{held}, preset {preset}, {train_cfg.steps} steps"
    )
    result = train(
        task,
        dataset,
        train_cfg,
        args.out,
        preset=preset,
        dataset_path=str(data_path),
        resume=args.resume,
        progress=not args.no_progress,
    )
    print(
        f"homer train {args.policy}: step {result.step}, {result.steps_per_s:.2f} steps/s, "
        f"{result.wall_s:.0f} s; checkpoint in {result.out_dir}"
    )
    return 0
