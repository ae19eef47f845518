"""Saliency maps over a point cloud, from a 3D salient point ``s``, with ``d_i = |p_i - s|``.

Soft target (supervision): ``w_i = max(0, 1 - d_i / r)`` normalised to sum 1 (all the mass on the
nearest point when none is within ``r``). Conditioning map (HoMeR-Cond's input channel):
``c_i = exp(-d_i^2 / sigma^2)``, not normalised. Batched: points (B, N, 3), salient points (B, 3),
in any one length unit.
"""

from __future__ import annotations

import torch


def soft_saliency_target(points: torch.Tensor, salient_point: torch.Tensor, radius: float) -> torch.Tensor:
    """(B, N) weights summing to 1 per row: ``max(0, 1 - d / radius)``, nearest point if all zero."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")
    if salient_point.shape != (points.shape[0], 3):
        raise ValueError(f"salient_point must be (B, 3), got {tuple(salient_point.shape)}")
    distance = torch.linalg.vector_norm(points - salient_point[:, None, :], dim=-1)
    weight = torch.clamp(1.0 - distance / radius, min=0.0)
    nearest = torch.nn.functional.one_hot(distance.argmin(dim=1), points.shape[1]).to(weight.dtype)
    empty = weight.sum(dim=1, keepdim=True) <= 0
    weight = torch.where(empty, nearest, weight)
    return weight / weight.sum(dim=1, keepdim=True)


def conditioning_map(points: torch.Tensor, salient_point: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, N) map ``exp(-d^2 / sigma^2)`` of HoMeR-Cond's extra input channel."""
    if points.ndim != 3 or points.shape[-1] != 3 or salient_point.shape != (points.shape[0], 3):
        raise ValueError("points must be (B, N, 3) and salient_point (B, 3)")
    squared = torch.sum((points - salient_point[:, None, :]) ** 2, dim=-1)
    return torch.exp(-squared / (sigma * sigma))
