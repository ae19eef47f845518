"""The dense policy in training: statistics, batches, model, loss, optimiser.

A sample has the keys of ``homer_policy.data.readers.DenseSamples``; actions and proprio are
normalised per dimension to [-1, 1] (:class:`~homer_policy.normalize.RangeNormalizer`), and the
model does the image augmentation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from homer_policy.config import DenseConfig, TrainConfig, config_to_json
from homer_policy.dense.model import DenseDiffusionModel
from homer_policy.normalize import RangeNormalizer

SAMPLE_KEYS: tuple[str, ...] = ("images", "proprio", "actions", "modes")


@dataclass
class DenseBatch:
    images: torch.Tensor  # (B, C, H, W, 3) uint8
    proprio: torch.Tensor  # (B, 8) normalised
    actions: torch.Tensor  # (B, horizon, 7) normalised
    modes: torch.Tensor  # (B, horizon) int64

    def to(self, device: torch.device | str) -> DenseBatch:
        return DenseBatch(**{k: v.to(device) for k, v in self.__dict__.items()})


def check_sample(sample: Mapping[str, Any], config: DenseConfig) -> None:
    """Raise ``ValueError`` naming what is missing or misshapen in a dense sample."""
    missing = [k for k in SAMPLE_KEYS if k not in sample]
    if missing:
        raise ValueError(f"dense sample is missing keys {missing}; it has {sorted(sample)}")
    images = np.asarray(sample["images"])
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[0] != len(config.cameras) or images.shape[-1] != 3:
        raise ValueError(
            f"dense sample 'images' must be uint8 ({len(config.cameras)}, H, W, 3), got {images.dtype} {images.shape}"
        )
    expected = {
        "proprio": (config.proprio_dim,),
        "actions": (config.horizon, config.action_dim),
        "modes": (config.horizon,),
    }
    for key, shape in expected.items():
        if np.shape(sample[key]) != shape:
            raise ValueError(f"dense sample {key!r} must have shape {shape}, got {np.shape(sample[key])}")


def fit_normalizers(
    dataset: Sequence[Mapping[str, Any]], config: DenseConfig, max_samples: int = 2000
) -> tuple[RangeNormalizer, RangeNormalizer]:
    """(action normaliser, proprio normaliser) of ``dataset``: from its own ``stats()`` when it has
    one (``DenseSamples.stats``, read without decoding images), else from up to ``max_samples``
    evenly spaced samples."""
    if len(dataset) == 0:
        raise ValueError("the dense dataset is empty")
    stats = getattr(dataset, "stats", None)
    if callable(stats):
        values = stats()
        actions = RangeNormalizer(
            low=tuple(map(float, values["actions"]["min"])), high=tuple(map(float, values["actions"]["max"]))
        )
        proprio = RangeNormalizer(
            low=tuple(map(float, values["proprio"]["min"])), high=tuple(map(float, values["proprio"]["max"]))
        )
    else:
        indices = np.unique(np.linspace(0, len(dataset) - 1, num=min(max_samples, len(dataset))).astype(int))
        samples = [dataset[int(i)] for i in indices]
        for sample in samples:
            check_sample(sample, config)
        actions = RangeNormalizer.fit(np.stack([s["actions"] for s in samples]))
        proprio = RangeNormalizer.fit(np.stack([s["proprio"] for s in samples]))
    if len(actions.low) != config.action_dim or len(proprio.low) != config.proprio_dim:
        raise ValueError(f"dataset statistics have {len(actions.low)} action / {len(proprio.low)} proprio dims")
    return actions, proprio


class DenseTraining:
    """Everything the training loop needs to know about the dense policy."""

    kind = "dense"

    def __init__(self, config: DenseConfig, actions: RangeNormalizer, proprio: RangeNormalizer) -> None:
        self.config = config
        self.actions = actions
        self.proprio = proprio

    @classmethod
    def from_dataset(cls, config: DenseConfig, dataset: Sequence[Mapping[str, Any]]) -> DenseTraining:
        return cls(config, *fit_normalizers(dataset, config))

    def normalization_json(self) -> dict[str, Any]:
        return {"actions": self.actions.to_json(), "proprio": self.proprio.to_json()}

    def model_config_json(self) -> dict[str, Any]:
        return config_to_json(self.config)

    def build_model(self) -> DenseDiffusionModel:
        return DenseDiffusionModel(self.config)

    def make_optimizer(self, params: Any, train: TrainConfig) -> torch.optim.Optimizer:
        """AdamW, as Diffusion Policy (``weight_decay`` from the train config)."""
        return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay, betas=(0.95, 0.999))

    def collate(self, samples: Sequence[Mapping[str, Any]], rng: np.random.Generator, train: bool) -> DenseBatch:
        del rng, train  # the random crop is drawn inside the model from the (per-step seeded) torch RNG
        for sample in samples:
            check_sample(sample, self.config)
        return DenseBatch(
            images=torch.from_numpy(np.stack([np.asarray(s["images"]) for s in samples])),
            proprio=torch.from_numpy(self.proprio.normalize(np.stack([s["proprio"] for s in samples]))),
            actions=torch.from_numpy(self.actions.normalize(np.stack([s["actions"] for s in samples]))),
            modes=torch.from_numpy(np.stack([np.asarray(s["modes"], dtype=np.int64) for s in samples])),
        )

    def loss(self, model: torch.nn.Module, batch: DenseBatch) -> tuple[torch.Tensor, dict[str, float]]:
        return model(batch.images, batch.proprio, batch.actions, batch.modes)
