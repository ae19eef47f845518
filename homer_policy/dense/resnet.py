"""ResNet-18 image encoder with GroupNorm, written out (no torchvision).

He et al.'s ResNet-18 with every BatchNorm replaced by ``GroupNorm(max(1, C // 16), C)``, as in
Diffusion Policy (BatchNorm interacts badly with the EMA of the weights).
"""

from __future__ import annotations

import torch
from torch import nn


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """``relu(x' + GN(conv(relu(GN(conv(x))))))`` with ``x'`` a strided 1x1 projection if needed."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.norm1 = group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.norm2 = group_norm(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), group_norm(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = torch.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        return torch.relu(out + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """(B, C, H, W) -> (B, 2K): expected image coordinates of K learned heat maps."""

    def __init__(self, in_channels: int, num_keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)
        self.num_keypoints = num_keypoints

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        batch, _, height, width = features.shape
        heat = self.keypoints(features).flatten(2).softmax(dim=-1)  # (B, K, H*W)
        ys = torch.linspace(-1.0, 1.0, height, device=features.device, dtype=heat.dtype)
        xs = torch.linspace(-1.0, 1.0, width, device=features.device, dtype=heat.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        expected_x = (heat * grid_x.reshape(1, 1, -1)).sum(-1)
        expected_y = (heat * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.stack([expected_x, expected_y], dim=-1).reshape(batch, 2 * self.num_keypoints)


class ResNet18Encoder(nn.Module):
    """Image (B, 3, H, W) in [-1, 1] -> feature (B, feature_dim).

    BasicBlock x [2, 2, 2, 2], channels ``w, 2w, 4w, 8w``, strides 1, 2, 2, 2 after a 7x7/2 stem and
    an optional 3x3/2 max-pool. The feature map is pooled by a spatial softmax (``K`` keypoints:
    expected (x, y) in [-1, 1]^2, 2K values) or a global average, then mapped linearly.
    """

    def __init__(
        self,
        width: int = 64,
        feature_dim: int = 512,
        pool: str = "spatial_softmax",
        num_keypoints: int = 32,
        stem_pool: bool = True,
    ) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False),
            group_norm(width),
            nn.ReLU(),
            nn.MaxPool2d(3, stride=2, padding=1) if stem_pool else nn.Identity(),
        )
        blocks: list[nn.Module] = []
        in_channels = width
        for stage, channels in enumerate((width, 2 * width, 4 * width, 8 * width)):
            stride = 1 if stage == 0 else 2
            blocks += [BasicBlock(in_channels, channels, stride), BasicBlock(channels, channels, 1)]
            in_channels = channels
        self.blocks = nn.Sequential(*blocks)
        if pool == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax(in_channels, num_keypoints)
            pooled = 2 * num_keypoints
        elif pool == "avg":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = in_channels
        else:
            raise ValueError(f"pool must be 'spatial_softmax' or 'avg', got {pool!r}")
        self.project = nn.Linear(pooled, feature_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.project(self.pool(self.blocks(self.stem(images))))
