"""Conditional 1D UNet denoiser of Diffusion Policy (Chi et al., 2023), written out.

Noisy normalised actions ``x`` (B, T, D), the diffusion step ``k`` (B,) and a global condition
``c`` (B, G) in, the predicted noise (B, T, D) out; every residual block is FiLM-conditioned on
``[emb(k), c]``.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """``[sin(k w_j), cos(k w_j)]`` with ``w_j = 10000^(-j / (dim/2 - 1))``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2 != 0 or dim < 4:
            raise ValueError(f"step embedding dim must be even and >= 4, got {dim}")
        self.dim = dim

    def forward(self, step: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=step.device) * (-math.log(10000.0) / (half - 1)))
        angles = step.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class Conv1dBlock(nn.Sequential):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, out_channels),
            nn.Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks with ``scale * h + bias`` from the condition between them, plus a residual."""

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_channels, out_channels, kernel_size, groups)
        self.block2 = Conv1dBlock(out_channels, out_channels, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond)[..., None].chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """``forward(x (B, T, D), k (B,), c (B, G))`` -> predicted noise (B, T, D).

    The step is embedded sinusoidally then by an MLP. Each residual block applies
    ``h <- scale(cond) * h + bias(cond)`` between its two ``Conv1d -> GroupNorm -> Mish`` layers.
    The encoder halves the time axis between levels (strided conv), the decoder doubles it back
    (transposed conv) with skip connections, consuming the skips of all levels but the first, as
    the reference implementation does.
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        step_embed_dim: int = 128,
        down_dims: tuple[int, ...] = (256, 512, 1024),
        kernel_size: int = 5,
        groups: int = 8,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = (action_dim, *down_dims)
        in_out = list(zip(dims[:-1], dims[1:]))

        def block(i: int, o: int) -> FiLMResidualBlock:
            return FiLMResidualBlock(i, o, cond_dim, kernel_size, groups)

        self.down = nn.ModuleList()
        for level, (dim_in, dim_out) in enumerate(in_out):
            last = level == len(in_out) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        block(dim_in, dim_out),
                        block(dim_out, dim_out),
                        nn.Conv1d(dim_out, dim_out, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for dim_in, dim_out in reversed(in_out[1:]):
            self.up.append(
                nn.ModuleList(
                    [block(2 * dim_out, dim_in), block(dim_in, dim_in), nn.ConvTranspose1d(dim_in, dim_in, 4, 2, 1)]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, sample: torch.Tensor, step: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        x = sample.transpose(1, 2)  # (B, D, T)
        cond = torch.cat([self.step_encoder(step), global_cond], dim=-1)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)
