"""``homer bench policy``: inference latency and training throughput of both policies.

One JSON object: per preset (random models), p50/p95 of a keypose prediction and of a dense chunk
at one thread, and training steps/s in the preset's number format and layout (and float32 where
that differs), against a float32 matmul timed in the same run (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args
from homer_policy.config import PRESETS, dense_preset, keypose_preset, train_preset

KEYPOSE_GOAL_MS = 50.0
DENSE_GOAL_MS = 150.0

PresetName = Literal[PRESETS]  # type: ignore[valid-type]


@dataclass(frozen=True)
class PolicyBenchConfig:
    """What ``homer bench policy`` measures."""

    presets: tuple[PresetName, ...] = PRESETS
    """presets to measure"""
    repeats: int = 30
    """timed predictions per policy for the cpu preset"""
    paper_repeats: int = 5
    """timed predictions per policy for the paper preset"""
    train_steps: int = 5
    """timed training steps (cpu preset; paper uses 2)"""
    paper_train_batch: int = 4
    """training batch size for the paper preset on CPU"""
    train_threads: int = field(default_factory=lambda: min(2, os.cpu_count() or 1))
    """torch threads for training steps"""


def register_bench(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "policy",
        help="keypose/dense inference latency and training steps/s per preset",
        description="Time keypose and dense inference and training steps per preset, against a float32 matmul "
        "timed in the same run; prints one JSON object.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, PolicyBenchConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(PolicyBenchConfig, args)))


def _percentiles(times_s: list[float]) -> dict[str, float]:
    ms = np.asarray(times_s) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "n": int(ms.size)}


def _time(fn: Any, repeats: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _matmul_reference(repeats: int = 50) -> dict[str, float]:
    import torch  # ``homer --help`` imports this module: torch only where a bench runs

    a, b = torch.randn(256, 256), torch.randn(256, 256)
    stats = _percentiles(_time(lambda: a @ b, repeats, warmup=5))
    stats["gflops_p50"] = 2 * 256**3 / (stats["p50"] * 1e-3) / 1e9
    return stats


def _train_rate(
    training: Any,
    samples: list[dict[str, Any]],
    batch_size: int,
    steps: int,
    lr: float,
    mixed_precision: str = "no",
    channels_last: bool = False,
) -> dict[str, Any]:
    import torch  # as in _matmul_reference

    model = training.build_model()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    rng = np.random.default_rng(0)
    autocast_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(mixed_precision)

    def step() -> None:
        batch = training.collate([samples[i % len(samples)] for i in range(batch_size)], rng, train=True)
        with torch.autocast("cpu", dtype=autocast_dtype, enabled=autocast_dtype is not None):
            loss, _ = training.loss(model, batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    times = _time(step, steps, warmup=1)
    return {
        "steps_per_s": float(1.0 / np.median(times)),
        "s_per_step_p50": float(np.median(times)),
        "batch_size": batch_size,
        "steps": steps,
        "mixed_precision": mixed_precision,
        "channels_last": channels_last,
    }


def _preset_train_rate(
    training: Any, samples: list[dict[str, Any]], batch_size: int, steps: int, train: Any
) -> dict[str, Any]:
    """Training steps/s in the preset's format and layout, and against float32 where they differ."""
    rate = _train_rate(training, samples, batch_size, steps, 1e-4, train.mixed_precision, train.channels_last)
    if train.mixed_precision != "no" or train.channels_last:
        reference = _train_rate(training, samples, batch_size, steps, 1e-4)
        rate["float32_steps_per_s"] = reference["steps_per_s"]
        rate["speedup_over_float32"] = rate["steps_per_s"] / reference["steps_per_s"]
    return rate


def _measure_preset(name: str, config: PolicyBenchConfig) -> dict[str, Any]:
    # torch, as in _matmul_reference (the policies and tasks import it)
    import torch

    from homer_policy.dense.policy import DensePolicy
    from homer_policy.dense.synthetic import dense_samples
    from homer_policy.dense.training import DenseTraining
    from homer_policy.keypose.policy import KeyposePolicy
    from homer_policy.keypose.synthetic import keypose_samples
    from homer_policy.keypose.training import KeyposeTraining

    paper = name == "paper"
    repeats = config.paper_repeats if paper else config.repeats
    keypose_data = keypose_samples(8, seed=1)
    dense_data = dense_samples(8, seed=1)
    keypose_task = KeyposeTraining.from_dataset(keypose_preset(name), keypose_data)
    dense_task = DenseTraining.from_dataset(dense_preset(name), dense_data)
    result: dict[str, Any] = {}

    torch.set_num_threads(1)
    torch.manual_seed(0)
    keypose = KeyposePolicy(keypose_task.build_model(), keypose_task.normalizer, preset=name)
    cloud, proprio = keypose_data[0]["point_cloud"], keypose_data[0]["proprio"]
    result["keypose_predict_ms"] = _percentiles(_time(lambda: keypose.predict(cloud, proprio), repeats))
    dense = DensePolicy(dense_task.build_model(), dense_task.actions, dense_task.proprio, preset=name)
    images, dense_proprio = dense_data[0]["images"], dense_data[0]["proprio"]
    result["dense_chunk_ms"] = _percentiles(_time(lambda: dense.predict(images, dense_proprio), repeats, warmup=1))
    result["dense_chunk_ms"]["ddim_steps"] = dense.config.num_inference_steps
    result["inference_threads"] = 1

    torch.set_num_threads(config.train_threads)
    batch_k = config.paper_train_batch if paper else 16
    batch_d = config.paper_train_batch if paper else 32
    steps = 2 if paper else config.train_steps
    result["keypose_train"] = _preset_train_rate(
        keypose_task, keypose_data, batch_k, steps, train_preset(name, "keypose")
    )
    result["dense_train"] = _preset_train_rate(dense_task, dense_data, batch_d, steps, train_preset(name, "dense"))
    result["train_threads"] = config.train_threads
    if paper:
        result["note"] = f"paper preset trained on CPU with batch {config.paper_train_batch} (not 64) for {steps} steps"
    return result


def run(config: PolicyBenchConfig) -> int:
    """Measure ``config.presets`` and print the JSON result."""
    import torch  # as in _matmul_reference

    torch.set_num_threads(1)
    reference_before = _matmul_reference()
    presets = {name: _measure_preset(name, config) for name in config.presets}
    torch.set_num_threads(1)
    reference_after = _matmul_reference()
    reference_ms = 0.5 * (reference_before["p50"] + reference_after["p50"])
    ratios: dict[str, float] = {}
    for name, values in presets.items():
        ratios[f"{name}_keypose_p50_over_matmul"] = values["keypose_predict_ms"]["p50"] / reference_ms
        ratios[f"{name}_dense_p50_over_matmul"] = values["dense_chunk_ms"]["p50"] / reference_ms
    if "cpu" in presets and "paper" in presets:
        ratios["paper_over_cpu_keypose_p50"] = (
            presets["paper"]["keypose_predict_ms"]["p50"] / presets["cpu"]["keypose_predict_ms"]["p50"]
        )
        ratios["paper_over_cpu_dense_p50"] = (
            presets["paper"]["dense_chunk_ms"]["p50"] / presets["cpu"]["dense_chunk_ms"]["p50"]
        )
    out: dict[str, Any] = {
        "bench": "policy",
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "reference": {
            "what": "float32 256x256 @ 256x256 matmul, 1 thread",
            "before": reference_before,
            "after": reference_after,
        },
        "presets": presets,
        "ratios": ratios,
    }
    if "cpu" in presets:
        out["goals"] = {
            "cpu_keypose_p50_ms": KEYPOSE_GOAL_MS,
            "cpu_dense_chunk_p50_ms": DENSE_GOAL_MS,
            "cpu_keypose_met": presets["cpu"]["keypose_predict_ms"]["p50"] < KEYPOSE_GOAL_MS,
            "cpu_dense_met": presets["cpu"]["dense_chunk_ms"]["p50"] < DENSE_GOAL_MS,
        }
    print(json.dumps(out, indent=2))
    return 0
