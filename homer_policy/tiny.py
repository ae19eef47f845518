"""Tiny random checkpoints for tests and benchmarks, saved with the project's checkpoint code.

Keypose and dense models of a few thousand parameters whose head biases put every decision far
from its threshold (so CPUs that round differently decide alike): an episode alternates keypose
decisions and one-action dense chunks, the gripper always closed, so the agent's retry of a missed
grasp runs too. A benchmark on them measures the plumbing, not the models.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence

import torch
from homer_client.vocabulary import dense_action_dim

from homer_policy.checkpoint import save_checkpoint
from homer_policy.config import DenseConfig, KeyposeConfig, config_to_json
from homer_policy.dense.model import DenseDiffusionModel
from homer_policy.keypose.model import KeyposeTransformer
from homer_policy.normalize import PointNormalizer, RangeNormalizer

CAMERAS: tuple[str, ...] = ("base1", "wrist")
KEYPOSE = KeyposeConfig(
    num_points=64,
    hidden_dim=32,
    num_layers=1,
    num_heads=2,
    dropout=0.0,
    attention_dropout=0.0,
    top_k=4,
    conditioned=True,
)
DENSE = DenseConfig(
    cameras=CAMERAS,
    resize_hw=(36, 36),
    crop_hw=(32, 32),
    resnet_width=8,
    resnet_stem_pool=False,
    spatial_softmax_keypoints=8,
    image_feature_dim=16,
    unet_down_dims=(64, 128),
    step_embed_dim=32,
    mode_head_hidden=32,
    num_inference_steps=3,
    horizon=16,
    execute_steps=8,
)
SWITCH_STEP = 0  # the tiny dense model predicts keypose after this action, dense after all others
IMAGE_HW = (40, 48)  # an image size for tests that is not the model's 36x36: the dense policy resizes


def save_keypose(directory: pathlib.Path, config: KeyposeConfig = KEYPOSE) -> pathlib.Path:
    """A keypose checkpoint (weights from ``torch.manual_seed(0)``): next mode always dense, gripper closed."""
    torch.manual_seed(0)
    model = KeyposeTransformer(config)
    with torch.no_grad():  # next mode: dense, and the gripper closed, clearly
        model.mode_head.bias.copy_(6.0 * (torch.arange(config.num_modes) == 1))  # modes: keypose, dense, ...
        model.gripper_head.bias.fill_(6.0)
    normalization = {"points": PointNormalizer(center_m=(0.5, 0.0, 0.4), scale_m=0.5).to_json()}
    meta = {
        "policy": "keypose",
        "preset": "tiny",
        "model_config": config_to_json(config),
        "normalization": normalization,
    }
    return save_checkpoint(directory, model.state_dict(), meta)


def save_dense(directory: pathlib.Path, config: DenseConfig = DENSE) -> pathlib.Path:
    """A dense checkpoint (weights from ``torch.manual_seed(1)``): keypose after ``SWITCH_STEP``, gripper closed."""
    torch.manual_seed(1)
    model = DenseDiffusionModel(config)
    bias = torch.zeros(config.horizon, config.num_modes)
    bias[:, 1] = 6.0  # dense ...
    bias[SWITCH_STEP] = 0.0
    bias[SWITCH_STEP, 0] = 6.0  # ... except keypose after action SWITCH_STEP
    with torch.no_grad():
        model.mode_head[-1].bias.copy_(bias.reshape(-1))
    base = ((-0.02,) * 3, (0.02,) * 3) if config.action_dim == 10 else ((), ())  # a base + arm row's base delta
    actions = RangeNormalizer(
        low=base[0] + (-0.02,) * 3 + (-0.1,) * 3 + (0.9,), high=base[1] + (0.02,) * 3 + (0.1,) * 3 + (1.0,)
    )
    proprio = RangeNormalizer(
        low=(0.0, -0.5, 0.0, -1.0, -1.0, -1.0, -1.0, 0.0), high=(1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    )
    meta = {
        "policy": "dense",
        "preset": "tiny",
        "model_config": config_to_json(config),
        "normalization": {"actions": actions.to_json(), "proprio": proprio.to_json()},
    }
    return save_checkpoint(directory, model.state_dict(), meta)


def save_tiny_policies(
    root: pathlib.Path, cameras: Sequence[str] = CAMERAS, control: str = "whole_body"
) -> pathlib.Path:
    """``root/keypose`` and ``root/dense`` (reading ``cameras``) of one control form (``base_arm``:
    HoMeR (B+A)'s, 10-wide dense rows); returns ``root`` (a ``--policy`` run folder)."""
    root = pathlib.Path(root)
    save_keypose(root / "keypose", dataclasses.replace(KEYPOSE, control=control))
    dense = dataclasses.replace(DENSE, cameras=tuple(cameras), control=control, action_dim=dense_action_dim(control))
    save_dense(root / "dense", dense)
    return root
