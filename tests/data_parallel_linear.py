"""Least squares through homer's training loop, for ``tests/test_data_parallel.py`` to run as
one process and under ``torchrun`` (``python tests/data_parallel_linear.py OUT_DIR``).

The loss is a per-sample mean and nothing is random, so ``P`` processes taking ``B / P``
samples each, with DDP averaging their gradients, must end where one process with batch ``B``
does (up to float rounding)."""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from homer_policy.config import TrainConfig
from homer_policy.train.loop import train


class Pairs:
    def __init__(self, x: torch.Tensor, y: torch.Tensor) -> None:
        self.x, self.y = x, y

    def to(self, device: torch.device | str) -> Pairs:
        return Pairs(self.x.to(device), self.y.to(device))


class LeastSquaresTask:
    kind = "keypose"  # any policy kind the checkpoint format knows

    def normalization_json(self) -> dict[str, Any]:
        return {}

    def model_config_json(self) -> dict[str, Any]:
        return {"in_features": 4, "out_features": 2}

    def build_model(self) -> nn.Module:
        return nn.Linear(4, 2)

    def make_optimizer(self, params: Any, train: TrainConfig) -> torch.optim.Optimizer:
        return torch.optim.SGD(params, lr=train.lr)

    def collate(self, samples: Sequence[Mapping[str, Any]], rng: np.random.Generator, train: bool) -> Pairs:
        del rng, train
        x = torch.tensor(np.stack([s["x"] for s in samples]), dtype=torch.float32)
        y = torch.tensor(np.stack([s["y"] for s in samples]), dtype=torch.float32)
        return Pairs(x, y)

    def loss(self, model: nn.Module, batch: Pairs) -> tuple[torch.Tensor, dict[str, float]]:
        return ((model(batch.x) - batch.y) ** 2).mean(), {}


def main(out_dir: str) -> None:
    rng = np.random.default_rng(0)
    data = [{"x": rng.normal(size=4), "y": rng.normal(size=2)} for _ in range(16)]
    cfg = TrainConfig(steps=6, batch_size=4, lr=0.1, warmup_steps=0, log_every=1, checkpoint_every=3, num_threads=1)
    train(LeastSquaresTask(), data, cfg, Path(out_dir), progress=False)


if __name__ == "__main__":
    main(sys.argv[1])
