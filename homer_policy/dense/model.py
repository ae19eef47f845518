"""The dense policy network: per-camera ResNet-18 encoders, a UNet denoiser and a mode head.

Condition ``c = [f_1(I_1), ..., f_C(I_C), proprio_n]``. ``forward`` is the training loss, so that
data-parallel wrappers see it: ``mean((eps_hat(x_k, k, c) - eps)^2)`` (DDPM noise prediction on
the normalised actions, ``k ~ U{0..T-1}``) plus the cross-entropy of the modes after each action,
predicted from ``c`` alone (a discrete label, not worth diffusing).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from homer_policy.config import DenseConfig
from homer_policy.dense.resnet import ResNet18Encoder
from homer_policy.dense.scheduler import DiffusionSchedule
from homer_policy.dense.unet import ConditionalUnet1D
from homer_policy.hue import hue_rotation_matrices


def rotate_hue(images: torch.Tensor, prob: float) -> torch.Tensor:
    """Images (B, C, 3, h, w) in [0, 1], each sample's cameras hue-rotated together with probability ``prob``.

    The angle is ``U(-pi, pi)`` per sample (:mod:`homer_policy.hue`); results are clamped back into [0, 1].
    """
    batch = images.shape[0]
    angles = (torch.rand(batch, device=images.device) * 2.0 - 1.0) * torch.pi
    angles = torch.where(torch.rand(batch, device=images.device) < prob, angles, torch.zeros_like(angles))
    rotation = torch.from_numpy(hue_rotation_matrices(angles.cpu().numpy())).to(images)
    return torch.einsum("bij,bcjhw->bcihw", rotation, images).clamp(0.0, 1.0)


class DenseDiffusionModel(nn.Module):
    def __init__(self, config: DenseConfig) -> None:
        super().__init__()
        self.config = config
        self.encoders = nn.ModuleList(
            ResNet18Encoder(
                width=config.resnet_width,
                feature_dim=config.image_feature_dim,
                pool=config.pool,
                num_keypoints=config.spatial_softmax_keypoints,
                stem_pool=config.resnet_stem_pool,
            )
            for _ in config.cameras
        )
        cond_dim = len(config.cameras) * config.image_feature_dim + config.proprio_dim
        self.unet = ConditionalUnet1D(
            action_dim=config.action_dim,
            global_cond_dim=cond_dim,
            step_embed_dim=config.step_embed_dim,
            down_dims=config.unet_down_dims,
            kernel_size=config.unet_kernel_size,
            groups=config.unet_groups,
        )
        self.mode_head = nn.Sequential(
            nn.Linear(cond_dim, config.mode_head_hidden),
            nn.Mish(),
            nn.Linear(config.mode_head_hidden, config.horizon * config.num_modes),
        )
        self.schedule = DiffusionSchedule(config.num_train_timesteps, config.beta_schedule)

    def preprocess(self, images: torch.Tensor, train: bool) -> torch.Tensor:
        """uint8 (B, C, H, W, 3) -> float (B, C, 3, h, w) in [-1, 1]: resized to ``resize_hw``,
        cropped to ``crop_hw`` (a uniform random offset per image in training, centred otherwise),
        in training hue-rotated with probability ``hue_rotation_prob`` per sample."""
        cfg = self.config
        if images.ndim != 5 or images.shape[1] != len(cfg.cameras) or images.shape[-1] != 3:
            raise ValueError(f"images must be (B, {len(cfg.cameras)}, H, W, 3) uint8, got {tuple(images.shape)}")
        batch, cams, height, width, _ = images.shape
        x = images.permute(0, 1, 4, 2, 3).reshape(batch * cams, 3, height, width).float() / 255.0
        if (height, width) != tuple(cfg.resize_hw):
            x = F.interpolate(x, size=tuple(cfg.resize_hw), mode="bilinear", align_corners=False, antialias=True)
        crop_h, crop_w = cfg.crop_hw
        max_y, max_x = cfg.resize_hw[0] - crop_h, cfg.resize_hw[1] - crop_w
        if train and (max_y > 0 or max_x > 0):
            ys = torch.randint(0, max_y + 1, (x.shape[0],)).tolist()
            xs = torch.randint(0, max_x + 1, (x.shape[0],)).tolist()
            x = torch.stack([img[:, y : y + crop_h, xx : xx + crop_w] for img, y, xx in zip(x, ys, xs)])
        else:
            y0, x0 = max_y // 2, max_x // 2
            x = x[:, :, y0 : y0 + crop_h, x0 : x0 + crop_w]
        x = x.reshape(batch, cams, 3, crop_h, crop_w)
        if train and cfg.hue_rotation_prob > 0:
            x = rotate_hue(x, cfg.hue_rotation_prob)
        return 2.0 * x - 1.0

    def condition(self, images: torch.Tensor, proprio_n: torch.Tensor, train: bool) -> torch.Tensor:
        """Global condition (B, C * feature_dim + 8) from uint8 images and normalised proprio (its
        end-effector x, y zeroed unless ``proprio_world_xy``)."""
        x = self.preprocess(images, train)
        features = [encoder(x[:, j]) for j, encoder in enumerate(self.encoders)]
        if not self.config.proprio_world_xy:
            proprio_n = torch.cat([torch.zeros_like(proprio_n[:, :2]), proprio_n[:, 2:]], dim=-1)
        return torch.cat([*features, proprio_n], dim=-1)

    def forward(
        self, images: torch.Tensor, proprio_n: torch.Tensor, actions_n: torch.Tensor, modes: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, float]]:
        cond = self.condition(images, proprio_n, train=self.training)
        noise = torch.randn_like(actions_n)
        steps = torch.randint(0, self.config.num_train_timesteps, (actions_n.shape[0],), device=actions_n.device)
        noisy = self.schedule.add_noise(actions_n, noise, steps)
        diffusion = F.mse_loss(self.unet(noisy, steps, cond), noise)
        mode_logits = self.mode_head(cond).reshape(-1, self.config.horizon, self.config.num_modes)
        mode = F.cross_entropy(mode_logits.reshape(-1, self.config.num_modes), modes.reshape(-1))
        return diffusion + mode, {"diffusion": float(diffusion.detach()), "mode": float(mode.detach())}

    def sample(
        self,
        images: torch.Tensor,
        proprio_n: torch.Tensor,
        num_inference_steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """DDIM-sampled normalised actions (B, horizon, action_dim) and mode logits (B, horizon, num_modes).

        With ``config.inference_samples`` S > 1, each observation's chunk is the mean of S
        samples denoised together (the condition repeated S times, S noise draws).
        """
        cfg = self.config
        cond = self.condition(images, proprio_n, train=False)
        samples = cfg.inference_samples
        repeated = cond.repeat_interleave(samples, dim=0)
        actions = self.schedule.ddim_sample(
            lambda x, k: self.unet(x, k, repeated),
            (repeated.shape[0], cfg.horizon, cfg.action_dim),
            num_inference_steps or cfg.num_inference_steps,
            generator=generator,
            device=cond.device,
        )
        actions = actions.reshape(cond.shape[0], samples, cfg.horizon, cfg.action_dim).mean(dim=1)
        return actions, self.mode_head(cond).reshape(-1, cfg.horizon, cfg.num_modes)
