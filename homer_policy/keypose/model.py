"""The keypose Transformer: a pre-norm encoder over a point set (no positional encoding).

Tokens: one per point, ``MLP([xyz_n, rgb(, cond)])`` (``xyz_n`` normalised by
:class:`~homer_policy.normalize.PointNormalizer`, ``rgb`` in [0, 1], HoMeR-Cond's conditioning map
value); one for proprioception (``PROPRIO_NAMES``); three learnable queries (orientation, gripper,
next mode). Each point ``i`` gets a saliency logit and an offset ``o_i = target_n - xyz_n_i``, so a
point plus its offset is the target, the convention of the loss and of inference.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from homer_client.vocabulary import PROPRIO_DIM
from torch import nn

from homer_policy.config import KeyposeConfig


@dataclass
class KeyposeOutput:
    """Raw network outputs for a batch of B clouds of N points."""

    saliency_logits: torch.Tensor  # (B, N)
    offsets: torch.Tensor  # (B, N, 3), target_n - xyz_n
    quaternion: torch.Tensor  # (B, 4), unnormalised (w, x, y, z)
    gripper_logit: torch.Tensor  # (B,)
    mode_logits: torch.Tensor  # (B, config.num_modes)


def _mlp(in_dim: int, hidden_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))


class EncoderLayer(nn.Module):
    """Pre-norm Transformer layer: ``x + Drop(MHA(LN(x)))`` then ``x + Drop(FF(LN(x)))``, with
    a separate attention-weight dropout (dropping the (B, H, N, N) weights dominates a CPU step,
    so the cpu preset sets it to 0)."""

    def __init__(self, dim: int, heads: int, ff_dim: int, dropout: float, attention_dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.attention_dropout = attention_dropout
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff_dim, dim))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, tokens, dim = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(batch, tokens, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        attended = F.scaled_dot_product_attention(
            qkv[0], qkv[1], qkv[2], dropout_p=self.attention_dropout if self.training else 0.0
        )
        x = x + self.dropout(self.proj(attended.transpose(1, 2).reshape(batch, tokens, dim)))
        return x + self.dropout(self.ff(self.norm2(x)))


class KeyposeTransformer(nn.Module):
    """Point-cloud Transformer of HoMeR (``config.conditioned`` adds the conditioning channel).

    Heads: per point a saliency logit and an offset (3, normalised units); orientation token -> raw
    quaternion (4, normalised by the consumer); gripper token -> logit of "closed"; mode token ->
    ``config.num_modes`` logits in ``PolicyMode.label`` order (keypose, dense, terminate[, base keypose]).
    """

    def __init__(self, config: KeyposeConfig) -> None:
        super().__init__()
        self.config = config
        d = config.hidden_dim
        self.point_embed = _mlp(config.point_channels, d)
        self.proprio_embed = _mlp(PROPRIO_DIM, d)
        self.query_tokens = nn.Parameter(torch.randn(3, d) * 0.02)  # orientation, gripper, mode
        self.layers = nn.ModuleList(
            EncoderLayer(d, config.num_heads, config.ff_multiplier * d, config.dropout, config.attention_dropout)
            for _ in range(config.num_layers)
        )
        self.final_norm = nn.LayerNorm(d)
        self.saliency_head = nn.Linear(d, 1)
        self.offset_head = nn.Linear(d, 3)
        self.quaternion_head = nn.Linear(d, 4)
        self.gripper_head = nn.Linear(d, 1)
        self.mode_head = nn.Linear(d, config.num_modes)

    def forward(self, points: torch.Tensor, proprio: torch.Tensor) -> KeyposeOutput:
        """``points`` (B, N, point_channels) normalised features, ``proprio`` (B, 8) normalised."""
        if points.ndim != 3 or points.shape[-1] != self.config.point_channels:
            raise ValueError(f"points must be (B, N, {self.config.point_channels}), got {tuple(points.shape)}")
        if proprio.shape != (points.shape[0], PROPRIO_DIM):
            raise ValueError(f"proprio must be (B, {PROPRIO_DIM}), got {tuple(proprio.shape)}")
        batch = points.shape[0]
        point_tokens = self.point_embed(points)
        proprio_token = self.proprio_embed(proprio)[:, None, :]
        queries = self.query_tokens[None].expand(batch, -1, -1)
        tokens = torch.cat([queries, proprio_token, point_tokens], dim=1)
        for layer in self.layers:
            tokens = layer(tokens)
        hidden = self.final_norm(tokens)
        per_point = hidden[:, 4:]
        return KeyposeOutput(
            saliency_logits=self.saliency_head(per_point).squeeze(-1),
            offsets=self.offset_head(per_point),
            quaternion=self.quaternion_head(hidden[:, 0]),
            gripper_logit=self.gripper_head(hidden[:, 1]).squeeze(-1),
            mode_logits=self.mode_head(hidden[:, 2]),
        )


def topk_position(
    xyz_n: torch.Tensor, offsets: torch.Tensor, saliency: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Target position (B, 3), normalised: mean of ``xyz_n_i + o_i`` over the ``k`` points of
    highest ``saliency`` (logits or probabilities, (B, N)); also returns their indices (B, k)."""
    k = min(k, xyz_n.shape[1])
    index = saliency.topk(k, dim=1).indices
    gathered = torch.gather(xyz_n + offsets, 1, index[..., None].expand(-1, -1, 3))
    return gathered.mean(dim=1), index
