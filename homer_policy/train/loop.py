"""The training loop shared by both policies, data-parallel through Hugging Face Accelerate.

Everything random in step ``s`` is a function of ``(seed, s, rank)`` (data order, per-sample
augmentations, torch's RNG re-seeded each step) and the learning rate a function of ``s``, so
``--resume`` from a checkpoint continues bitwise as if the run had not stopped (same device and
thread count). Under ``accelerate launch`` or ``ACCELERATE_USE_CPU=1 torchrun`` the ``P`` processes
each take ``B / P`` samples of the global batch ``B`` and DDP averages their gradients.
"""

from __future__ import annotations

import json
import logging
import os
import random
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from accelerate import Accelerator
from accelerate.state import AcceleratorState
from torch import nn
from tqdm import tqdm

from homer_policy.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    TRAINING_STATE_FILE,
    CheckpointError,
    load_tensors,
    read_config,
    save_checkpoint,
)
from homer_policy.config import TrainConfig, config_to_json
from homer_policy.train.ema import EMA
from homer_policy.train.schedule import cosine_with_warmup

_LOGGER = logging.getLogger(__name__)

CHECKPOINTS_DIR = "checkpoints"
METRICS_FILE = "metrics.jsonl"
# Train-config fields that may differ when resuming (they change no tensor of the run so far).
RESUMABLE_CHANGES = frozenset(
    {"steps", "log_every", "checkpoint_every", "keep_checkpoints", "num_workers", "num_threads", "preload_data"}
)


class Batch(Protocol):
    def to(self, device: torch.device | str) -> Batch: ...


class PolicyTraining(Protocol):
    """What the loop needs from a policy (see ``KeyposeTraining`` and ``DenseTraining``)."""

    kind: str

    def normalization_json(self) -> dict[str, Any]: ...
    def model_config_json(self) -> dict[str, Any]: ...
    def build_model(self) -> nn.Module: ...
    def make_optimizer(self, params: Any, train: TrainConfig) -> torch.optim.Optimizer: ...
    def collate(self, samples: Sequence[Mapping[str, Any]], rng: np.random.Generator, train: bool) -> Batch: ...
    def loss(self, model: nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]: ...


@dataclass
class TrainResult:
    out_dir: Path
    start_step: int
    step: int
    losses: list[float] = field(default_factory=list)  # process 0's loss of every step run here
    steps_per_s: float = 0.0
    wall_s: float = 0.0


def step_seed(seed: int, step: int, rank: int) -> int:
    """A 63-bit torch seed for ``(seed, step, rank)``."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(2, dtype=np.uint32).view(np.uint64)[0] >> 1)


def batch_indices(num_samples: int, batch_size: int, seed: int, step: int) -> list[int]:
    """Dataset indices of the global batch of ``step`` (epoch-wise seeded permutations).

    Epoch ``e`` visits the samples in ``default_rng([seed, e]).permutation(n)``; step ``s`` takes the
    positions ``[s B, (s + 1) B)`` of the concatenated epochs (process ``rank`` then its ``B / P`` slice).
    """
    if num_samples == 0:
        raise ValueError("the dataset is empty")
    out: list[int] = []
    position = step * batch_size
    while len(out) < batch_size:
        epoch, offset = divmod(position, num_samples)
        order = np.random.default_rng([seed, epoch]).permutation(num_samples)
        take = order[offset : offset + batch_size - len(out)]
        out.extend(int(i) for i in take)
        position += take.size
    return out


class _StepBatches(torch.utils.data.Dataset):
    """Item ``s`` is process ``rank``'s collated batch of step ``s`` (so DataLoader workers
    can prefetch it)."""

    def __init__(
        self, training: PolicyTraining, dataset: Sequence[Mapping[str, Any]], cfg: TrainConfig, rank: int, world: int
    ) -> None:
        self.training, self.dataset, self.cfg, self.rank, self.world = training, dataset, cfg, rank, world
        self.local = cfg.batch_size // world

    def __len__(self) -> int:
        return self.cfg.steps

    def __getitem__(self, step: int) -> Batch:
        indices = batch_indices(len(self.dataset), self.cfg.batch_size, self.cfg.seed, step)
        mine = indices[self.rank * self.local : (self.rank + 1) * self.local]
        rng = np.random.default_rng([self.cfg.seed, step, self.rank])
        return self.training.collate([self.dataset[i] for i in mine], rng, train=True)


def _identity(batch: Batch) -> Batch:
    return batch


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The newest complete ``checkpoints/step_*`` directory of ``out_dir`` (with training state)."""
    root = Path(out_dir) / CHECKPOINTS_DIR
    if not root.is_dir():
        return None
    done = [p for p in root.glob("step_*") if (p / CONFIG_FILE).is_file() and (p / TRAINING_STATE_FILE).is_file()]
    return max(done, key=lambda p: int(p.name.split("_")[1])) if done else None


def _optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for index, values in state["state"].items():
        for key, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optimizer.{index}.{key}"] = value
            else:
                scalars[f"{index}.{key}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _optimizer_from_tensors(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if not name.startswith("optimizer."):
            continue
        _, index, key = name.split(".", 2)
        state.setdefault(int(index), {})[key] = value
    for name, value in meta.get("scalars", {}).items():
        index, key = name.split(".", 1)
        state.setdefault(int(index), {})[key] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def _check_resume(meta: dict[str, Any], training: PolicyTraining, cfg: TrainConfig) -> None:
    if meta["policy"] != training.kind:
        raise CheckpointError(f"cannot resume a {training.kind} run from a {meta['policy']} checkpoint")
    if meta["model_config"] != json.loads(json.dumps(training.model_config_json())):
        raise CheckpointError("the model config differs from the checkpoint's; resume with the same settings")
    saved = meta["train_config"]
    now = json.loads(json.dumps(config_to_json(cfg)))
    changed = sorted(k for k in now if k not in RESUMABLE_CHANGES and saved.get(k) != now[k])
    if changed:
        raise CheckpointError(f"train settings {changed} differ from the checkpoint's; resume with the same values")
    if meta["normalization"] != json.loads(json.dumps(training.normalization_json())):
        raise CheckpointError("the dataset statistics differ from the checkpoint's: resume on the same data")


def train(
    training: PolicyTraining,
    dataset: Sequence[Mapping[str, Any]],
    cfg: TrainConfig,
    out_dir: str | Path,
    *,
    preset: str = "",
    dataset_path: str = "",
    resume: bool = False,
    progress: bool = True,
) -> TrainResult:
    """Train ``training``'s model on ``dataset`` for ``cfg.steps`` steps into ``out_dir``.

    ``cfg.num_threads`` (if > 0) holds for the run only: torch's thread count is given back
    afterwards, so that what the same process does next (the benchmark's evaluation cells)
    runs as it would have without the training.

    ``out_dir`` receives ``checkpoints/step_NNNNNNN/`` (periodic and final checkpoints with raw
    weights, optimiser tensors, EMA weights and update count; the ``keep_checkpoints`` newest kept),
    ``model.safetensors`` + ``config.json`` (the newest EMA weights, what ``load_policy(out)``
    loads) and ``metrics.jsonl`` (every ``log_every`` steps: process 0's losses averaged over the
    window, lr, EMA decay, gradient norm, steps/s). Process 0 alone writes. Data-parallel runs
    follow one process's path up to rounding where the loss is a per-sample mean and augmentations
    (drawn per rank) are off.
    """
    threads_before = torch.get_num_threads()
    if cfg.num_threads > 0:
        torch.set_num_threads(cfg.num_threads)
    try:
        return _train(
            training,
            dataset,
            cfg,
            Path(out_dir),
            preset=preset,
            dataset_path=dataset_path,
            resume=resume,
            progress=progress,
        )
    finally:
        torch.set_num_threads(threads_before)


def _train(
    training: PolicyTraining,
    dataset: Sequence[Mapping[str, Any]],
    cfg: TrainConfig,
    out_dir: Path,
    *,
    preset: str,
    dataset_path: str,
    resume: bool,
    progress: bool,
) -> TrainResult:
    if len(dataset) == 0:
        raise ValueError("cannot train on an empty dataset")
    # Accelerate keeps its settings in a process-wide singleton that refuses a second
    # mixed_precision; one process training several runs (the benchmark: keypose in float32,
    # then dense in bf16) starts each from fresh settings. The distributed state is kept.
    AcceleratorState._reset_state(reset_partial_state=False)
    accelerator = Accelerator(mixed_precision=cfg.mixed_precision)
    world, rank = accelerator.num_processes, accelerator.process_index
    launched = int(os.environ.get("WORLD_SIZE", "1"))
    if launched != world:
        # Each process would otherwise train the whole run alone and race on ``out_dir``.
        raise RuntimeError(
            f"{launched} processes were launched (WORLD_SIZE) but Accelerate runs {world}: without GPUs "
            "set ACCELERATE_USE_CPU=1 for data-parallel training on CPU processes (torchrun), or launch one process"
        )
    if cfg.batch_size % world != 0:
        raise ValueError(f"batch size {cfg.batch_size} must be divisible by the {world} processes")

    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)
    model = training.build_model()
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    ema = EMA(model, cfg.ema_power, cfg.ema_inv_gamma, cfg.ema_max_decay)
    optimizer = training.make_optimizer(model.parameters(), cfg)

    start_step = 0
    checkpoint = latest_checkpoint(out_dir)
    if checkpoint is not None and not resume:
        raise CheckpointError(
            f"{out_dir} already holds checkpoints ({checkpoint.name}); pass --resume or another --out"
        )
    if resume and checkpoint is not None:
        meta = read_config(checkpoint)
        _check_resume(meta, training, cfg)
        state = load_tensors(checkpoint / TRAINING_STATE_FILE)
        model.load_state_dict({k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")})
        optimizer.load_state_dict(_optimizer_from_tensors(state, meta["optimizer"]))
        ema.load_state_dict(load_tensors(checkpoint / MODEL_FILE), meta["ema_updates"])
        start_step = int(meta["step"])
        if accelerator.is_local_main_process:
            _LOGGER.info("resuming %s from step %d", out_dir, start_step)
    if start_step >= cfg.steps:
        return TrainResult(out_dir=out_dir, start_step=start_step, step=start_step)

    model, optimizer = accelerator.prepare(model, optimizer)
    ema.shadow = {k: v.to(accelerator.device) for k, v in ema.shadow.items()}
    loader = torch.utils.data.DataLoader(
        _StepBatches(training, dataset, cfg, rank, world),
        batch_size=None,
        sampler=range(start_step, cfg.steps),
        num_workers=cfg.num_workers,
        collate_fn=_identity,
        persistent_workers=False,
    )

    main = accelerator.is_main_process
    metrics_path = out_dir / METRICS_FILE
    if main:
        out_dir.mkdir(parents=True, exist_ok=True)
        _truncate_metrics(metrics_path, start_step)

    def save(step: int, summary: dict[str, Any]) -> None:
        accelerator.wait_for_everyone()
        if main:
            raw = accelerator.unwrap_model(model).state_dict()
            opt_tensors, opt_meta = _optimizer_to_tensors(
                optimizer.optimizer if hasattr(optimizer, "optimizer") else optimizer
            )
            meta = {
                "policy": training.kind,
                "preset": preset,
                "model_config": training.model_config_json(),
                "train_config": config_to_json(cfg),
                "normalization": training.normalization_json(),
                "dataset": dataset_path,
                "num_samples": len(dataset),
                "num_processes": world,
                "step": step,
                "ema_updates": ema.num_updates,
                "optimizer": opt_meta,
                "metrics": summary,
            }
            training_state = {f"model.{k}": v for k, v in raw.items()} | opt_tensors
            step_dir = out_dir / CHECKPOINTS_DIR / f"step_{step:07d}"
            save_checkpoint(step_dir, ema.state_dict(), meta, training_state)
            save_checkpoint(out_dir, ema.state_dict(), meta)
            old = sorted((p for p in (out_dir / CHECKPOINTS_DIR).glob("step_*") if p != step_dir), key=lambda p: p.name)
            for stale in old[: max(0, len(old) - (cfg.keep_checkpoints - 1))]:
                shutil.rmtree(stale, ignore_errors=True)
        accelerator.wait_for_everyone()

    result = TrainResult(out_dir=out_dir, start_step=start_step, step=start_step)
    window: list[dict[str, float]] = []
    bar = tqdm(
        total=cfg.steps,
        initial=start_step,
        desc=f"train {training.kind}",
        disable=not (progress and main),
        dynamic_ncols=True,
    )
    t0 = time.perf_counter()
    window_t0 = t0
    step = start_step
    for step, batch in zip(range(start_step, cfg.steps), loader):
        lr = cosine_with_warmup(step, cfg.lr, cfg.warmup_steps, cfg.steps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        torch.manual_seed(step_seed(cfg.seed, step, rank))
        model.train()
        batch = batch.to(accelerator.device)
        with accelerator.autocast():
            loss, terms = training.loss(model, batch)
        accelerator.backward(loss)
        grad_norm = accelerator.clip_grad_norm_(model.parameters(), cfg.grad_clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        decay = ema.update(accelerator.unwrap_model(model))
        loss_value = float(loss.detach())
        result.losses.append(loss_value)
        window.append({"loss": loss_value, **terms, "grad_norm": float(grad_norm)})
        bar.update(1)
        done = step + 1
        if done % cfg.log_every == 0 or done == cfg.steps:
            now = time.perf_counter()
            rate = len(window) / max(now - window_t0, 1e-9)
            record = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
            record |= {"step": done, "lr": lr, "ema_decay": decay, "steps_per_s": rate}
            bar.set_postfix(loss=f"{record['loss']:.4f}", steps_per_s=f"{rate:.2f}")
            if main:
                with metrics_path.open("a") as f:
                    f.write(json.dumps(record) + "\n")
            window, window_t0 = [], now
        if done % cfg.checkpoint_every == 0 or done == cfg.steps:
            elapsed = time.perf_counter() - t0
            recent = result.losses[-cfg.log_every :]
            save(
                done,
                {
                    "loss": float(np.mean(recent)),
                    "steps_per_s": (done - start_step) / max(elapsed, 1e-9),
                    "wall_s_this_run": elapsed,
                },
            )
    bar.close()
    result.step = step + 1
    result.wall_s = time.perf_counter() - t0
    result.steps_per_s = (result.step - start_step) / max(result.wall_s, 1e-9)
    return result


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines past ``step`` (left by a run that stopped after its last checkpoint)."""
    if not path.is_file():
        return
    if step == 0:
        path.unlink()
        return
    keep = [line for line in path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= step]
    path.write_text("".join(line + "\n" for line in keep))
