"""The keypose policy in training: statistics, batches, model, loss, optimiser.

A sample is a dict with the keys of :data:`SAMPLE_KEYS` (see
``homer_policy.data.readers.KeyposeSamples``); :meth:`KeyposeTraining.collate` turns a list of them
into a :class:`~homer_policy.keypose.loss.KeyposeBatch`, augmenting in training.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from homer_policy.config import KeyposeConfig, TrainConfig, config_to_json
from homer_policy.hue import rotate_rgb
from homer_policy.keypose import augment
from homer_policy.keypose.loss import KeyposeBatch, keypose_loss
from homer_policy.keypose.model import KeyposeTransformer
from homer_policy.keypose.saliency import conditioning_map
from homer_policy.normalize import PointNormalizer

SAMPLE_KEYS: tuple[str, ...] = (
    "point_cloud",
    "proprio",
    "salient_point",
    "target_position",
    "target_quaternion",
    "target_gripper",
    "next_mode",
)


def check_sample(sample: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` naming what is missing or misshapen in a keypose sample."""
    missing = [k for k in SAMPLE_KEYS if k not in sample]
    if missing:
        raise ValueError(f"keypose sample is missing keys {missing}; it has {sorted(sample)}")
    shapes = {"proprio": (8,), "salient_point": (3,), "target_position": (3,), "target_quaternion": (4,)}
    for key, shape in shapes.items():
        if np.shape(sample[key]) != shape:
            raise ValueError(f"keypose sample {key!r} must have shape {shape}, got {np.shape(sample[key])}")
    cloud_shape = np.shape(sample["point_cloud"])
    if len(cloud_shape) != 2 or cloud_shape[1] != 6:
        raise ValueError(f"keypose sample 'point_cloud' must be (N, 6), got {cloud_shape}")


def fit_point_normalizer(
    dataset: Sequence[Mapping[str, Any]], max_samples: int = 256, seed: int = 0
) -> PointNormalizer:
    """Fit on up to ``max_samples`` evenly spaced samples: their clouds (256 random points each),
    salient points, targets and end-effector positions."""
    if len(dataset) == 0:
        raise ValueError("the keypose dataset is empty")
    rng = np.random.default_rng(seed)
    indices = np.unique(np.linspace(0, len(dataset) - 1, num=min(max_samples, len(dataset))).astype(int))
    chunks: list[np.ndarray] = []
    for index in indices:
        sample = dataset[int(index)]
        check_sample(sample)
        cloud = np.asarray(sample["point_cloud"], dtype=np.float32)
        chunks.append(augment.subsample(cloud, min(256, cloud.shape[0]), rng)[:, :3])
        chunks.append(np.stack([sample["salient_point"], sample["target_position"], np.asarray(sample["proprio"])[:3]]))
    return PointNormalizer.fit(np.concatenate(chunks, axis=0))


class KeyposeTraining:
    """Everything the training loop needs to know about the keypose policy."""

    kind = "keypose"

    def __init__(self, config: KeyposeConfig, normalizer: PointNormalizer) -> None:
        self.config = config
        self.normalizer = normalizer

    @classmethod
    def from_dataset(cls, config: KeyposeConfig, dataset: Sequence[Mapping[str, Any]]) -> KeyposeTraining:
        return cls(config, fit_point_normalizer(dataset))

    def normalization_json(self) -> dict[str, Any]:
        return {"points": self.normalizer.to_json()}

    def model_config_json(self) -> dict[str, Any]:
        return config_to_json(self.config)

    def build_model(self) -> KeyposeTransformer:
        return KeyposeTransformer(self.config)

    def make_optimizer(self, params: Any, train: TrainConfig) -> torch.optim.Optimizer:
        """Adam, as in the paper (``weight_decay`` from the train config, 0 by default)."""
        return torch.optim.Adam(params, lr=train.lr, weight_decay=train.weight_decay)

    def collate(self, samples: Sequence[Mapping[str, Any]], rng: np.random.Generator, train: bool) -> KeyposeBatch:
        """One batch; per sample, with every random choice drawn from ``rng``:

        1. ``num_points`` random points of the stored cloud;
        2. training only: one random translation (``translate_aug_m`` cube) applied to the cloud,
           the salient point, the target position and the end-effector position; with
           ``drop_rgb_prob`` the colours are zeroed (else, in a sample that gets the conditioning
           map, hue-rotated with ``cond_hue_rotation_prob``); with ``distractor_prob`` blobs of
           random points are pasted in;
        3. positions normalised by the checkpoint's :class:`~homer_policy.normalize.PointNormalizer`;
        4. HoMeR-Cond: with ``cond_given_prob`` (always at evaluation, ``train=False``) the sample
           gets the conditioning map as its 7th channel, its saliency term is masked out and its
           offsets are regressed around the map's centre (``KeyposeBatch.offset_point``); else the
           channel is zero and saliency is supervised. The centre is the annotated salient point,
           in training replaced by the sample's ``prompted_point`` (``cond_point_prompted``, where
           it has one) or else by a cloud point within ``cond_point_surface_m`` of it
           (:func:`~homer_policy.keypose.augment.surface_point_near`), then moved by
           ``N(0, cond_point_noise_m^2)`` per axis.
        """
        cfg = self.config
        clouds, proprios, salients, cond_points, targets, given = [], [], [], [], [], []
        for sample in samples:
            check_sample(sample)
            cloud = augment.subsample(np.asarray(sample["point_cloud"], dtype=np.float32), cfg.num_points, rng)
            proprio = np.asarray(sample["proprio"], dtype=np.float32).copy()
            salient = np.asarray(sample["salient_point"], dtype=np.float32).copy()
            target = np.asarray(sample["target_position"], dtype=np.float32).copy()
            given.append(cfg.conditioned and (not train or rng.random() < cfg.cond_given_prob))
            if train:
                shift = augment.random_translation(cfg.translate_aug_m, rng)
                cloud = cloud.copy()
                cloud[:, :3] += shift
                proprio[:3] += shift
                salient += shift
                target += shift
                if rng.random() < cfg.drop_rgb_prob:
                    cloud = augment.drop_rgb(cloud)
                elif given[-1] and rng.random() < cfg.cond_hue_rotation_prob:
                    cloud[:, 3:6] = rotate_rgb(cloud[:, 3:6], rng.uniform(-np.pi, np.pi))
                if rng.random() < cfg.distractor_prob:
                    cloud = augment.add_distractors(
                        cloud,
                        salient,
                        rng,
                        cfg.distractor_max_clusters,
                        cfg.distractor_cluster_points,
                        cfg.distractor_radius_m,
                        keep_out_m=2.0 * cfg.salient_radius_m,
                    )
            # The map's centre only: the supervision keeps the annotation.
            prompted = np.asarray(sample.get("prompted_point", (np.nan,) * 3), dtype=np.float32)
            if train and cfg.cond_point_prompted and np.all(np.isfinite(prompted)):
                cond_point = prompted + shift
            elif train and cfg.cond_point_surface_m > 0:
                cond_point = augment.surface_point_near(cloud[:, :3], salient, cfg.cond_point_surface_m, rng)
            else:
                cond_point = salient
            if train and cfg.cond_point_noise_m > 0:
                cond_point = cond_point + rng.normal(0.0, cfg.cond_point_noise_m, 3).astype(np.float32)
            cloud[:, :3] = self.normalizer.normalize(cloud[:, :3])
            proprio[:3] = self.normalizer.normalize(proprio[:3])
            clouds.append(cloud)
            proprios.append(proprio)
            salients.append(self.normalizer.normalize(salient))
            cond_points.append(self.normalizer.normalize(cond_point))
            targets.append(self.normalizer.normalize(target))
        points = torch.from_numpy(np.stack(clouds))
        salient_n = torch.from_numpy(np.stack(salients))
        given_t = torch.tensor(given, dtype=torch.float32)
        offset_point = None
        if cfg.conditioned:
            cond_n = torch.from_numpy(np.stack(cond_points))
            cond = conditioning_map(points[..., :3], cond_n, cfg.cond_sigma_m / self.normalizer.scale_m)
            offset_point = torch.where(given_t[:, None] > 0, cond_n, salient_n)
            points = torch.cat([points, (cond * given_t[:, None])[..., None]], dim=-1)
        quaternions = np.stack([np.asarray(s["target_quaternion"], dtype=np.float32) for s in samples])
        quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
        return KeyposeBatch(
            points=points,
            proprio=torch.from_numpy(np.stack(proprios)),
            salient_point=salient_n,
            target_position=torch.from_numpy(np.stack(targets)),
            target_quaternion=torch.from_numpy(quaternions),
            target_gripper=torch.tensor([float(s["target_gripper"]) for s in samples], dtype=torch.float32),
            next_mode=torch.tensor([int(s["next_mode"]) for s in samples], dtype=torch.int64),
            saliency_supervised=1.0 - given_t,
            offset_point=offset_point,
        )

    def loss(self, model: torch.nn.Module, batch: KeyposeBatch) -> tuple[torch.Tensor, dict[str, float]]:
        output = model(batch.points, batch.proprio)
        return keypose_loss(output, batch, self.config.salient_radius_m / self.normalizer.scale_m)
