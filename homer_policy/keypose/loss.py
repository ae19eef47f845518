"""Training objective of the keypose Transformer: the unweighted sum of five terms (saliency,
offsets, orientation, gripper, next mode), all in normalised units.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from homer_policy.keypose.model import KeyposeOutput
from homer_policy.keypose.saliency import soft_saliency_target


@dataclass
class KeyposeBatch:
    """One batch for the keypose model, everything already normalised (positions in the
    units of :class:`~homer_policy.normalize.PointNormalizer`)."""

    points: torch.Tensor  # (B, N, C) network input: xyz_n, rgb (, cond map)
    proprio: torch.Tensor  # (B, 8)
    salient_point: torch.Tensor  # (B, 3) normalised
    target_position: torch.Tensor  # (B, 3) normalised
    target_quaternion: torch.Tensor  # (B, 4)
    target_gripper: torch.Tensor  # (B,) in {0, 1}
    next_mode: torch.Tensor  # (B,) int64
    saliency_supervised: torch.Tensor  # (B,) float mask, 1 = saliency term applies
    # Where the offsets are regressed (B, 3) normalised: the annotated salient point, or on
    # HoMeR-Cond's conditioned half the conditioning point the sample was given (the points
    # inference takes its top-k from). None: the salient point.
    offset_point: torch.Tensor | None = None

    @property
    def xyz(self) -> torch.Tensor:
        return self.points[..., :3]

    def to(self, device: torch.device | str) -> KeyposeBatch:
        return KeyposeBatch(**{k: None if v is None else v.to(device) for k, v in self.__dict__.items()})


def keypose_loss(output: KeyposeOutput, batch: KeyposeBatch, radius_n: float) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its terms (floats, for logging); ``radius_n`` is the soft-target radius in
    normalised units.

    With ``w`` the soft saliency target (rows sum to 1) and ``m_b = 1`` where sample ``b``'s
    saliency is supervised (0 on HoMeR-Cond's conditioned half, whose map is an input):

    1. saliency: ``sum_b m_b KL_b / max(1, sum_b m_b)``, ``KL_b = -sum_i w_bi log softmax(l_b)_i
       + sum_i w_bi log w_bi`` (the cross-entropy's gradient, 0 at the target);
    2. offsets: ``mean_b sum_i v_bi smoothL1(o_bi, target_n_b - xyz_n_bi)`` (mean over xyz) with
       ``v = w``, except on the conditioned half, where ``v`` is the soft target around the given
       (noised) point: at inference the top-k points are the ones nearest it;
    3. orientation: ``mean((q_hat - s q)^2)``, ``q_hat`` normalised, ``s = sign(q_hat . q)``;
    4. gripper: binary cross-entropy with logits against the 0/1 target;
    5. next mode: 3-way cross-entropy.
    """
    target = soft_saliency_target(batch.xyz, batch.salient_point, radius_n)
    log_probs = F.log_softmax(output.saliency_logits, dim=1)
    entropy = -(target * torch.log(target.clamp(min=1e-12))).sum(dim=1)
    saliency_ce = -(target * log_probs).sum(dim=1) - entropy
    mask = batch.saliency_supervised
    saliency = (saliency_ce * mask).sum() / mask.sum().clamp(min=1.0)

    offset_target = batch.target_position[:, None, :] - batch.xyz
    offset_error = F.smooth_l1_loss(output.offsets, offset_target, reduction="none", beta=0.05).mean(dim=-1)
    offset_weights = (
        target if batch.offset_point is None else soft_saliency_target(batch.xyz, batch.offset_point, radius_n)
    )
    offset = (offset_weights * offset_error).sum(dim=1).mean()

    quaternion_hat = F.normalize(output.quaternion, dim=-1)
    sign = torch.sign((quaternion_hat * batch.target_quaternion).sum(dim=-1, keepdim=True)).detach()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    orientation = F.mse_loss(quaternion_hat, sign * batch.target_quaternion)

    gripper = F.binary_cross_entropy_with_logits(output.gripper_logit, batch.target_gripper)
    mode = F.cross_entropy(output.mode_logits, batch.next_mode)

    total = saliency + offset + orientation + gripper + mode
    terms = {
        "saliency": float(saliency.detach()),
        "offset": float(offset.detach()),
        "orientation": float(orientation.detach()),
        "gripper": float(gripper.detach()),
        "mode": float(mode.detach()),
    }
    return total, terms
