"""Keypose inference on numpy inputs.

:meth:`KeyposePolicy.predict` takes a world-frame cloud (N, 6), proprioception (8,) and,
for HoMeR-Cond, an optional salient point (3,), and returns a :class:`KeyposePrediction`:

- the cloud is reduced to ``num_points`` points with a fixed-seed random subset (every point
  if it has at most that many), normalised with the checkpoint's statistics;
- saliency: HoMeR (and HoMeR-Cond without a salient point, conditioning channel zero) uses
  the softmax of its saliency logits; HoMeR-Cond given a salient point uses the soft target of
  that point (``max(0, 1 - d / r)``, normalised) -- the conditioned half of training never
  supervises the logits, so the given point decides which points vote;
- position = mean of ``point_i + offset_i`` over the ``top_k`` most salient points, back in
  world metres; quaternion = normalised orientation head, ``w >= 0``; gripper = sigmoid of
  the gripper logit (probability of closed); mode = argmax of the mode head.

An unconditioned model ignores ``salient_point``. ``saliency`` in the result has one value
per *input* point (0 for points left out by the subset).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from homer.geometry import quat_canonical, quat_normalize
from homer_policy.checkpoint import MODEL_FILE, CheckpointError, load_tensors, read_config
from homer_policy.config import KeyposeConfig, config_from_json
from homer_policy.keypose.model import KeyposeTransformer, topk_position
from homer_policy.keypose.saliency import conditioning_map, soft_saliency_target
from homer_policy.normalize import PointNormalizer

MODES: tuple[str, ...] = ("keypose", "dense", "terminate")


@dataclass(frozen=True)
class KeyposePrediction:
    position: NDArray[np.float64]  # (3,) end-effector target, world frame, m
    quaternion: NDArray[np.float64]  # (4,) wxyz, w >= 0, world frame
    gripper: float  # probability that the gripper is closed at the target, in [0, 1]
    next_mode: int  # 0 keypose, 1 dense, 2 terminate
    mode_probs: NDArray[np.float64]  # (3,)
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
        meta = read_config(directory)
        if meta["policy"] != "keypose":
            raise CheckpointError(f"{directory} holds a {meta['policy']} policy, not a keypose policy")
        config = config_from_json(KeyposeConfig, meta["model_config"])
        model = KeyposeTransformer(config)
        state = load_tensors(Path(directory) / MODEL_FILE)
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise CheckpointError(f"{directory}: weights do not match the config (missing {missing}, unexpected {unexpected})")
        normalizer = PointNormalizer.from_json(meta["normalization"]["points"])
        return cls(model, normalizer, preset=str(meta.get("preset", "")), device=device)

    @torch.inference_mode()
    def predict(
        self,
        point_cloud: NDArray[np.floating],
        proprio: NDArray[np.floating],
        salient_point: NDArray[np.floating] | None = None,
    ) -> KeyposePrediction:
        cloud = np.asarray(point_cloud, dtype=np.float32)
        if cloud.ndim != 2 or cloud.shape[1] != 6 or cloud.shape[0] == 0:
            raise ValueError(f"point_cloud must be (N, 6) xyz+rgb with N > 0, got shape {cloud.shape}")
        if not np.all(np.isfinite(cloud)):
            raise ValueError("point_cloud has non-finite values")
        proprio_np = np.asarray(proprio, dtype=np.float32)
        if proprio_np.shape != (8,):
            raise ValueError(f"proprio must be (8,) = ee position (3), quaternion wxyz (4), gripper (1); got {proprio_np.shape}")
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
        proprio_n[:3] = self.normalizer.normalize(proprio_n[:3])

        points = torch.from_numpy(used)[None].to(self.device)
        given = self.config.conditioned and salient_point is not None
        if self.config.conditioned:
            if given:
                salient_n = torch.from_numpy(self.normalizer.normalize(np.asarray(salient_point))[None]).to(self.device)
                cond = conditioning_map(points[..., :3], salient_n, self.config.cond_sigma_m / self.normalizer.scale_m)
            else:
                cond = torch.zeros(points.shape[:2], device=self.device)
            points = torch.cat([points, cond[..., None]], dim=-1)
        output = self.model(points, torch.from_numpy(proprio_n)[None].to(self.device))
        if given:
            saliency = soft_saliency_target(
                points[..., :3], salient_n, self.config.salient_radius_m / self.normalizer.scale_m
            )
        else:
            saliency = torch.softmax(output.saliency_logits.float(), dim=1)
        position_n, _ = topk_position(points[..., :3], output.offsets, saliency, self.config.top_k)

        quaternion = quat_canonical(quat_normalize(output.quaternion[0].float().cpu().numpy()))
        mode_probs = torch.softmax(output.mode_logits.float(), dim=-1)[0].cpu().numpy().astype(np.float64)
        saliency_full = np.zeros(n_input, dtype=np.float64)
        saliency_full[subset] = saliency[0].cpu().numpy()
        return KeyposePrediction(
            position=self.normalizer.denormalize(position_n[0].cpu().numpy()),
            quaternion=quaternion,
            gripper=float(torch.sigmoid(output.gripper_logit.float())[0]),
            next_mode=int(mode_probs.argmax()),
            mode_probs=mode_probs,
            saliency=saliency_full,
        )
