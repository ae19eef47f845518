"""Keypose inference on numpy inputs: a world-frame cloud (N, 6), proprioception (8,) and, for
HoMeR-Cond, an optional salient point (3,) in; a :class:`KeyposePrediction` out.

Position = mean of ``point_i + offset_i`` over the ``top_k`` most salient points (world metres);
quaternion = the normalised orientation head, ``w >= 0``; gripper = probability of closed;
mode = argmax of the mode head (a ``PolicyMode.label``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from homer_client.geometry import quat_canonical, quat_normalize
from homer_client.vocabulary import PROPRIO_DIM, PROPRIO_EE_POSITION_WORLD
from numpy.typing import NDArray

from homer_policy.checkpoint import load_model
from homer_policy.config import KeyposeConfig
from homer_policy.keypose.model import KeyposeTransformer, topk_position
from homer_policy.keypose.saliency import conditioning_map, soft_saliency_target
from homer_policy.normalize import PointNormalizer


@dataclass(frozen=True)
class KeyposePrediction:
    position: NDArray[np.float64]  # (3,) end-effector target, world frame, m
    quaternion: NDArray[np.float64]  # (4,) wxyz, w >= 0, world frame
    gripper: float  # probability that the gripper is closed at the target, in [0, 1]
    next_mode: int  # the PolicyMode.label of the mode after the keypose
    mode_probs: NDArray[np.float64]  # (num_modes,), in label order
    saliency: NDArray[np.float64]  # (N,) per input point, sums to 1


class KeyposePolicy:
    """A keypose Transformer with its normalisation, ready for numpy inference."""

    def __init__(
        self,
        model: KeyposeTransformer,
        normalizer: PointNormalizer,
        *,
        preset: str = "",
        device: str = "cpu",
        subset_seed: int = 0,
    ) -> None:
        self.model = model.to(device).eval()
        self.config: KeyposeConfig = model.config
        self.normalizer = normalizer
        self.preset = preset
        self.device = torch.device(device)
        self.subset_seed = subset_seed

    @classmethod
    def from_checkpoint(cls, directory: str | Path, device: str = "cpu") -> KeyposePolicy:
        """The policy of a keypose checkpoint directory (:func:`homer_policy.checkpoint.load_model`)."""
        model, meta = load_model(directory, "keypose", KeyposeConfig, KeyposeTransformer)
        normalizer = PointNormalizer.from_json(meta["normalization"]["points"])
        return cls(model, normalizer, preset=str(meta.get("preset", "")), device=device)

    def points_used(self, n_input: int) -> int:
        """How many points of an ``n_input``-point cloud the model reads: ``min(n_input, num_points)``."""
        return min(int(n_input), int(self.config.num_points))

    def predict(
        self,
        point_cloud: NDArray[np.floating],
        proprio: NDArray[np.floating],
        salient_point: NDArray[np.floating] | None = None,
    ) -> KeyposePrediction:
        """One decision: :meth:`predict_batch` of one request.

        The cloud is reduced to ``num_points`` with a fixed-seed random subset (every point if it has
        no more) and normalised with the checkpoint's statistics. Saliency is the softmax of the
        logits, or, for HoMeR-Cond given ``salient_point``, that point's soft target
        (``max(0, 1 - d / r)``, normalised): training never supervises the logits of the conditioned
        half, so the given point decides which points vote. An unconditioned model ignores
        ``salient_point``. The result's ``saliency`` has one value per *input* point (0 for points
        left out by the subset).
        """
        return self.predict_batch([point_cloud], [proprio], [salient_point])[0]

    @torch.inference_mode()
    def predict_batch(
        self,
        point_clouds: Sequence[NDArray[np.floating]],
        proprios: Sequence[NDArray[np.floating]],
        salient_points: Sequence[NDArray[np.floating] | None] | None = None,
    ) -> list[KeyposePrediction]:
        """Decisions for B requests in one forward pass; request ``i`` gets what :meth:`predict`
        gives it alone (up to float rounding of the batched matrix products).

        Each request keeps its own deterministic parts: its cloud's fixed-seed subset, its
        conditioning channel (the map of its salient point, or zeros without one) and its
        saliency (soft target of its point, or the softmax of its logits). The clouds must
        reduce to the same number of points (:meth:`points_used`), so that they stack.
        """
        if not (len(point_clouds) == len(proprios) and len(point_clouds) >= 1):
            raise ValueError(
                f"predict_batch needs B >= 1 clouds and as many proprios, got {len(point_clouds)} and {len(proprios)}"
            )
        salients = list(salient_points) if salient_points is not None else [None] * len(point_clouds)
        if len(salients) != len(point_clouds):
            raise ValueError(
                f"salient_points: expected {len(point_clouds)} entries (None for none), got {len(salients)}"
            )
        prepared = [self._prepare(c, p, s) for c, p, s in zip(point_clouds, proprios, salients)]
        sizes = sorted({points.shape[0] for points, *_ in prepared})
        if len(sizes) > 1:
            raise ValueError(
                f"predict_batch: the clouds reduce to different numbers of points {sizes}; batch equal sizes"
            )
        points = torch.from_numpy(np.stack([points for points, *_ in prepared])).to(self.device)
        proprio_t = torch.from_numpy(np.stack([proprio for _, proprio, *_ in prepared])).to(self.device)
        given = [i for i, (_, _, salient, *_) in enumerate(prepared) if self.config.conditioned and salient is not None]
        if given:
            rows = torch.tensor(given, device=self.device)
            salient_n = torch.from_numpy(np.stack([prepared[i][2] for i in given])).to(self.device)
        if self.config.conditioned:
            cond = torch.zeros(points.shape[:2], device=self.device)
            if given:
                cond[rows] = conditioning_map(
                    points[rows, :, :3], salient_n, self.config.cond_sigma_m / self.normalizer.scale_m
                )
            points = torch.cat([points, cond[..., None]], dim=-1)
        output = self.model(points, proprio_t)
        saliency = torch.softmax(output.saliency_logits.float(), dim=1)
        if given:
            saliency[rows] = soft_saliency_target(
                points[rows, :, :3], salient_n, self.config.salient_radius_m / self.normalizer.scale_m
            )
        position_n, _ = topk_position(points[..., :3], output.offsets, saliency, self.config.top_k)

        quaternions = output.quaternion.float().cpu().numpy()
        mode_probs = torch.softmax(output.mode_logits.float(), dim=-1).cpu().numpy().astype(np.float64)
        grippers = torch.sigmoid(output.gripper_logit.float()).cpu().numpy()
        positions = position_n.cpu().numpy()
        saliency_np = saliency.cpu().numpy()
        predictions = []
        for i, (_, _, _, subset, n_input) in enumerate(prepared):
            saliency_full = np.zeros(n_input, dtype=np.float64)
            saliency_full[subset] = saliency_np[i]
            predictions.append(
                KeyposePrediction(
                    position=self.normalizer.denormalize(positions[i]),
                    quaternion=quat_canonical(quat_normalize(quaternions[i])),
                    gripper=float(grippers[i]),
                    next_mode=int(mode_probs[i].argmax()),
                    mode_probs=mode_probs[i],
                    saliency=saliency_full,
                )
            )
        return predictions

    def _prepare(
        self,
        point_cloud: NDArray[np.floating],
        proprio: NDArray[np.floating],
        salient_point: NDArray[np.floating] | None,
    ) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | None, NDArray[np.int64], int]:
        """One request checked and normalised: (points used (n, 6), proprio (8,), salient point
        (3,) or None, the subset's indices into the input cloud, the input's point count)."""
        cloud = np.asarray(point_cloud, dtype=np.float32)
        if cloud.ndim != 2 or cloud.shape[1] != 6 or cloud.shape[0] == 0:
            raise ValueError(f"point_cloud must be (N, 6) xyz+rgb with N > 0, got shape {cloud.shape}")
        if not np.all(np.isfinite(cloud)):
            raise ValueError("point_cloud has non-finite values")
        proprio_np = np.asarray(proprio, dtype=np.float32)
        if proprio_np.shape != (PROPRIO_DIM,):
            raise ValueError(
                f"proprio must be (8,) = ee position (3), quaternion wxyz (4), gripper (1); got {proprio_np.shape}"
            )
        if not np.all(np.isfinite(proprio_np)):
            raise ValueError(f"proprio must be finite in float32, got {proprio_np.tolist()}")
        if salient_point is not None and np.shape(salient_point) != (3,):
            raise ValueError(f"salient_point must be (3,) world metres or None, got {np.shape(salient_point)}")

        n_input = cloud.shape[0]
        if n_input > self.config.num_points:
            rng = np.random.default_rng(self.subset_seed)
            subset = np.sort(rng.choice(n_input, size=self.config.num_points, replace=False))
        else:
            subset = np.arange(n_input)
        used = cloud[subset].copy()
        used[:, :3] = self.normalizer.normalize(used[:, :3])
        proprio_n = proprio_np.copy()
        position = PROPRIO_EE_POSITION_WORLD
        proprio_n[position] = self.normalizer.normalize(proprio_n[position])
        salient_n = self.normalizer.normalize(np.asarray(salient_point)) if salient_point is not None else None
        return used, proprio_n, salient_n, subset, n_input
