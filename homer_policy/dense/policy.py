"""Dense inference on numpy inputs: one uint8 frame per camera and proprioception (8,) in, an
unnormalised action chunk out.

``actions`` (horizon, 7) = delta position world (m), delta rotation vector world (rad), absolute
gripper; ``modes`` (horizon,) the mode after each action (a ``PolicyMode.label``). The caller
executes the first ``config.execute_steps``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from homer_client.vocabulary import PROPRIO_DIM
from numpy.typing import NDArray

from homer_policy.checkpoint import load_model
from homer_policy.config import DenseConfig
from homer_policy.dense.model import DenseDiffusionModel
from homer_policy.normalize import RangeNormalizer


@dataclass(frozen=True)
class DensePrediction:
    actions: NDArray[np.float64]  # (horizon, 7)
    modes: NDArray[np.int64]  # (horizon,) PolicyMode.label of the mode after each action
    mode_probs: NDArray[np.float64]  # (horizon, num_modes), in label order


class DensePolicy:
    """A dense diffusion model with its action and proprioception normalisers, ready for numpy
    inference.

    The sampling noise comes from the policy's own generator, seeded at construction and by
    :meth:`reseed`, so a fresh or reseeded policy is reproducible. A caller keeping several noise
    streams over one model (the policy server: one per session) passes its own generator from
    :meth:`make_generator`; ``reseed(s)`` and ``make_generator(s)`` draw the same noise.
    """

    def __init__(
        self,
        model: DenseDiffusionModel,
        actions: RangeNormalizer,
        proprio: RangeNormalizer,
        *,
        preset: str = "",
        device: str = "cpu",
        seed: int = 0,
    ) -> None:
        self.model = model.to(device).eval()
        self.config: DenseConfig = model.config
        self.actions = actions
        self.proprio = proprio
        self.preset = preset
        self.device = torch.device(device)
        self.generator = self.make_generator(seed)

    def make_generator(self, seed: int) -> torch.Generator:
        """A generator for the sampling noise on the policy's device, seeded with ``seed``."""
        return torch.Generator(device=self.device).manual_seed(int(seed))

    def reseed(self, seed: int) -> None:
        """Restart the policy's own noise stream from ``seed``."""
        self.generator = self.make_generator(seed)

    def set_inference(self, execute_steps: int | None = None, inference_samples: int | None = None) -> None:
        """Override the checkpoint's inference settings (training never reads them); None keeps one."""
        changes = {
            k: v
            for k, v in (("execute_steps", execute_steps), ("inference_samples", inference_samples))
            if v is not None
        }
        self.config = replace(self.config, **changes)  # validated like any DenseConfig
        self.model.config = self.config

    @classmethod
    def from_checkpoint(cls, directory: str | Path, device: str = "cpu", seed: int = 0) -> DensePolicy:
        """The policy of a dense checkpoint directory (:func:`homer_policy.checkpoint.load_model`),
        its noise seeded with ``seed``."""
        model, meta = load_model(directory, "dense", DenseConfig, DenseDiffusionModel)
        norm = meta["normalization"]
        return cls(
            model,
            RangeNormalizer.from_json(norm["actions"]),
            RangeNormalizer.from_json(norm["proprio"]),
            preset=str(meta.get("preset", "")),
            device=device,
            seed=seed,
        )

    def _check_inputs(
        self, images: NDArray[np.uint8], proprio: NDArray[np.floating]
    ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        images = np.asarray(images)
        cams = len(self.config.cameras)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[0] != cams or images.shape[-1] != 3:
            raise ValueError(
                f"images must be uint8 ({cams}, H, W, 3) for cameras {list(self.config.cameras)}, "
                f"got {images.dtype} {images.shape}"
            )
        proprio_np = np.asarray(proprio, dtype=np.float32)
        if proprio_np.shape != (PROPRIO_DIM,) or not np.all(np.isfinite(proprio_np)):
            raise ValueError(
                f"proprio must be 8 finite values (ee position, quaternion wxyz, gripper), got {proprio_np.shape}"
            )
        return images, proprio_np

    @torch.inference_mode()
    def predict(
        self,
        images: NDArray[np.uint8],
        proprio: NDArray[np.floating],
        generator: torch.Generator | None = None,
    ) -> DensePrediction:
        """One action chunk from frames (n_cams, H, W, 3) in ``config.cameras`` order, sampled with
        ``num_inference_steps`` DDIM steps; the noise comes from ``generator`` if given, else the
        policy's own."""
        images, proprio_np = self._check_inputs(images, proprio)
        image_t = torch.from_numpy(np.ascontiguousarray(images))[None].to(self.device)
        proprio_t = torch.from_numpy(self.proprio.normalize(proprio_np))[None].to(self.device)
        actions_n, mode_logits = self.model.sample(
            image_t, proprio_t, generator=self.generator if generator is None else generator
        )
        return self._prediction(actions_n[0], mode_logits[0])

    @torch.inference_mode()
    def predict_batch(
        self,
        images: Sequence[NDArray[np.uint8]],
        proprios: Sequence[NDArray[np.floating]],
        generators: Sequence[torch.Generator | None],
    ) -> list[DensePrediction]:
        """B chunks in one pass of the encoders and of each denoising step; chunk ``i`` is what
        :meth:`predict` gives ``(images[i], proprios[i], generators[i])`` alone, up to float
        rounding of the batched products (a batch of one is exactly :meth:`predict`).

        Each element's initial noise, (S, horizon, action_dim) with S = ``inference_samples``,
        is drawn from its own generator (``None``: the policy's) in the order of the batch and
        the draws are stacked, so no element's noise depends on the others. DDIM with eta = 0
        draws nothing after that. Every element's frames must have the same H x W.
        """
        if not (len(images) == len(proprios) == len(generators) and len(images) >= 1):
            raise ValueError(
                f"predict_batch needs B >= 1 images, proprios and generators, got {len(images)}, {len(proprios)}, {len(generators)}"
            )
        if len(images) == 1:
            return [self.predict(images[0], proprios[0], generators[0])]
        checked = [self._check_inputs(i, p) for i, p in zip(images, proprios)]
        sizes = sorted({tuple(i.shape[1:3]) for i, _ in checked})
        if len(sizes) > 1:
            raise ValueError(f"predict_batch: frames of different sizes {sizes}; batch equal sizes")
        cfg = self.config
        image_t = torch.from_numpy(np.stack([i for i, _ in checked])).to(self.device)
        proprio_t = torch.from_numpy(np.stack([self.proprio.normalize(p) for _, p in checked])).to(self.device)
        cond = self.model.condition(image_t, proprio_t, train=False)
        samples = cfg.inference_samples
        noise = torch.cat(
            [
                torch.randn(
                    (samples, cfg.horizon, cfg.action_dim),
                    generator=self.generator if g is None else g,
                    device=self.device,
                )
                for g in generators
            ]
        )
        actions_n = self._denoise(noise, cond.repeat_interleave(samples, dim=0))
        actions_n = actions_n.reshape(len(images), samples, cfg.horizon, cfg.action_dim).mean(dim=1)
        mode_logits = self.model.mode_head(cond).reshape(-1, cfg.horizon, cfg.num_modes)
        return [self._prediction(a, m) for a, m in zip(actions_n, mode_logits)]

    def _denoise(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """DDIM (eta = 0) from the initial noise ``x`` under the condition ``cond``."""
        unet = self.model.unet
        return self.model.schedule.ddim_denoise(lambda x_t, t: unet(x_t, t, cond), x, self.config.num_inference_steps)

    def _prediction(self, actions_n: torch.Tensor, mode_logits: torch.Tensor) -> DensePrediction:
        """One chunk from its normalised actions (horizon, action_dim) and mode logits (horizon, num_modes)."""
        mode_probs = torch.softmax(mode_logits.float(), dim=-1).cpu().numpy().astype(np.float64)
        return DensePrediction(
            actions=self.actions.denormalize(actions_n.float().cpu().numpy()),
            modes=mode_probs.argmax(axis=-1).astype(np.int64),
            mode_probs=mode_probs,
        )
