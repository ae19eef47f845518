"""Typed configurations of HoMeR's learned policies and their training, with named presets.

:class:`KeyposeConfig` (the point-cloud Transformer, HoMeR and HoMeR-Cond), :class:`DenseConfig`
(Diffusion Policy) and :class:`TrainConfig` hold plain JSON values, so a checkpoint's
``config.json`` holds the whole configuration. Presets: ``paper`` (the paper's sizes, for a GPU)
and ``cpu`` (20 demonstrations train on a 2-core CPU in about 15 and 20 minutes); the preset
functions say what each setting does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from homer_client.vocabulary import ControlForm, dense_action_dim, num_policy_modes

from homer_policy.train import precision

PRESETS: tuple[str, ...] = ("cpu", "paper")
PolicyKind = Literal["keypose", "dense"]


@dataclass(frozen=True)
class KeyposeConfig:
    """The keypose Transformer and its training-time augmentations.

    Geometry (all lengths in metres, in the world frame of the point cloud):

    - ``salient_radius_m`` -- radius ``r`` of the soft saliency target: point ``i`` at
      distance ``d_i`` from the annotated salient point gets weight ``max(0, 1 - d_i / r)``,
      normalised to sum 1 (the nearest point alone if none is within ``r``).
    - ``cond_sigma_m`` -- HoMeR-Cond's input channel: ``exp(-d_i^2 / sigma^2)`` around the
      externally given salient point.
    - ``translate_aug_m`` -- side of the cube of the spatial augmentation: cloud, salient point,
      target and end-effector position move together by ``U(-a/2, a/2)`` per axis.
    """

    num_points: int = 1024
    hidden_dim: int = 512
    num_layers: int = 6
    num_heads: int = 8
    ff_multiplier: int = 4
    dropout: float = 0.1
    attention_dropout: float = 0.1
    top_k: int = 10
    salient_radius_m: float = 0.03
    conditioned: bool = False
    cond_sigma_m: float = 0.05
    cond_given_prob: float = 0.5
    translate_aug_m: float = 0.05
    drop_rgb_prob: float = 0.0
    distractor_prob: float = 0.0
    distractor_max_clusters: int = 3
    distractor_cluster_points: int = 24
    distractor_radius_m: float = 0.03
    temporal_augmentation: float = 0.2
    # HoMeR-Cond: with this probability a training sample that gets the conditioning map also has
    # its cloud's colours hue-rotated by one angle ~ U(-pi, pi) (``homer_policy.hue``). The map
    # names the object, so the target's colour must not matter; the samples without the map keep
    # their colours, so the policy still finds the demonstrated object unprompted.
    cond_hue_rotation_prob: float = 0.0
    # HoMeR-Cond: standard deviation (m, per axis) of Gaussian noise on the conditioning map's
    # centre in training. At inference the point comes from a keypoint model pointing at the
    # object's visible surface, not its annotated centre, so the policy must place the keypose
    # from the object's points near the given one rather than from the point itself.
    cond_point_noise_m: float = 0.0
    # HoMeR-Cond: with a radius > 0, the conditioning map's centre in training is one of the
    # sample's cloud points within this radius of the annotated salient point (uniformly; the
    # annotated point if there is none), before ``cond_point_noise_m``. A keypoint model points
    # at a pixel of the object, so the point it gives is on the surface the cameras see, toward
    # them and above the object's centre; this trains the policy on such points.
    cond_point_surface_m: float = 0.0
    # HoMeR-Cond: centre the conditioning map in training on the point a keypoint backend gave
    # for the episode's prompt in the sample's own observation (``prompted_point``, written by
    # ``homer keypoints annotate``), then ``cond_point_noise_m``: the policy learns where the
    # keypose lies relative to the point the backend it will be run with really gives. Samples
    # without a prompted point fall back to ``cond_point_surface_m`` around the annotation.
    cond_point_prompted: bool = False
    # The demonstrations' control form (``ControlForm``): ``base_arm`` adds the ``base_keypose``
    # class to the mode head, and the agent drives the base to the keypose with the arm held.
    control: str = "whole_body"

    @property
    def num_modes(self) -> int:
        """Classes of the next-mode head (``num_policy_modes``)."""
        return num_policy_modes(self.control)

    def __post_init__(self) -> None:
        ControlForm.parse(self.control, "KeyposeConfig.control")
        if self.hidden_dim % self.num_heads != 0:
            raise ValueError(f"hidden_dim {self.hidden_dim} must be divisible by num_heads {self.num_heads}")
        if self.top_k < 1 or self.top_k > self.num_points:
            raise ValueError(f"top_k must be in [1, num_points={self.num_points}], got {self.top_k}")
        for name in (
            "cond_given_prob",
            "drop_rgb_prob",
            "distractor_prob",
            "dropout",
            "attention_dropout",
            "cond_hue_rotation_prob",
        ):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} is a probability in [0, 1], got {value}")
        if self.salient_radius_m <= 0 or self.cond_sigma_m <= 0:
            raise ValueError("salient_radius_m and cond_sigma_m must be positive")
        if self.cond_point_noise_m < 0 or self.cond_point_surface_m < 0:
            raise ValueError(
                f"cond_point_noise_m and cond_point_surface_m must be >= 0, got {self.cond_point_noise_m}, "
                f"{self.cond_point_surface_m}"
            )

    @property
    def point_channels(self) -> int:
        """Per-point input features: xyz (3) + rgb (3) [+ conditioning saliency map (1)]."""
        return 7 if self.conditioned else 6


@dataclass(frozen=True)
class DenseConfig:
    """The Diffusion-Policy dense policy.

    Images: each camera's uint8 frame is resized to ``resize_hw``, then cropped to
    ``crop_hw`` (random crop in training, centre crop at inference), scaled to [-1, 1] and
    encoded by its own ResNet-18 (GroupNorm, base width ``resnet_width``) with a spatial-softmax
    (or global-average) pool and a linear layer to ``image_feature_dim``.

    Condition: concat(camera features, normalised proprio (8)). Actions: ``horizon`` x 7
    (delta position world, delta rotation vector world, absolute gripper), normalised per
    dimension to [-1, 1], denoised by a FiLM-conditioned 1D UNet predicting the noise.
    Modes (the mode after each action, 0 keypose / 1 dense / 2 terminate [/ 3 base keypose])
    come from a small MLP classification head on the same condition, one ``num_modes``-way logit
    vector per step.
    """

    cameras: tuple[str, ...] = ("base1", "base2", "wrist")
    resize_hw: tuple[int, int] = (128, 128)
    crop_hw: tuple[int, int] = (116, 116)
    resnet_width: int = 64
    resnet_stem_pool: bool = True
    pool: Literal["spatial_softmax", "avg"] = "spatial_softmax"
    spatial_softmax_keypoints: int = 32
    image_feature_dim: int = 512
    proprio_dim: int = 8
    horizon: int = 16
    execute_steps: int = 8
    action_dim: int = 7
    unet_down_dims: tuple[int, ...] = (256, 512, 1024)
    unet_kernel_size: int = 5
    unet_groups: int = 8
    step_embed_dim: int = 128
    mode_head_hidden: int = 256
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    # Inference: each chunk is the mean of this many DDIM samples for the one observation
    # (drawn as a batch; the encoders run once). Averaging cuts the sampling noise of a
    # unimodal action distribution; where the demonstrations are multimodal the mean can fall
    # between modes, so the default is one sample, as in Diffusion Policy.
    inference_samples: int = 1
    beta_schedule: Literal["squaredcos_cap_v2", "linear"] = "squaredcos_cap_v2"
    # Training data: only the dense segments (HoMeR), or every step (the DP (WBC) baseline).
    train_on_all_steps: bool = False
    # Colour augmentation: with this probability per training sample, every camera's image of
    # the sample is turned about the grey axis of RGB space by one angle ~ U(-pi, pi) (a hue
    # rotation: greys stay grey, saturation and brightness are kept).
    hue_rotation_prob: float = 0.0
    # Whether the condition sees the end effector's world x, y. False zeroes those two
    # normalised proprio entries: a grasp is steered by what the cameras see, and 20
    # demonstrations' world positions are few enough to be memorised.
    proprio_world_xy: bool = True
    # The demonstrations' control form (``ControlForm``): ``base_arm`` rows are 10 wide (a base
    # pose delta, the end effector's delta in the base frame, the gripper) and the mode head
    # has the ``base_keypose`` class.
    control: str = "whole_body"

    @property
    def num_modes(self) -> int:
        """Classes of the per-step mode head (``num_policy_modes``)."""
        return num_policy_modes(self.control)

    def __post_init__(self) -> None:
        ControlForm.parse(self.control, "DenseConfig.control")
        if self.action_dim != dense_action_dim(self.control):
            raise ValueError(
                f"a {self.control} dense policy has {dense_action_dim(self.control)}-wide actions, "
                f"got action_dim {self.action_dim}"
            )
        if len(self.cameras) == 0:
            raise ValueError("the dense policy needs at least one camera")
        if any(c > r for c, r in zip(self.crop_hw, self.resize_hw)):
            raise ValueError(f"crop_hw {self.crop_hw} must fit inside resize_hw {self.resize_hw}")
        if self.horizon % (2 ** (len(self.unet_down_dims) - 1)) != 0:
            raise ValueError(f"horizon {self.horizon} must be divisible by 2^(levels-1) of the UNet")
        if not 1 <= self.execute_steps <= self.horizon:
            raise ValueError("execute_steps must be in [1, horizon]")
        if not 1 <= self.num_inference_steps <= self.num_train_timesteps:
            raise ValueError("num_inference_steps must be in [1, num_train_timesteps]")
        if self.inference_samples < 1:
            raise ValueError(f"inference_samples must be >= 1, got {self.inference_samples}")
        if not 0.0 <= self.hue_rotation_prob <= 1.0:
            raise ValueError(f"hue_rotation_prob is a probability in [0, 1], got {self.hue_rotation_prob}")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation as in the paper: Adam (keypose) / AdamW (dense), cosine lr with warmup,
    gradient clipping, EMA of the weights with decay annealed towards ``ema_max_decay``
    (Diffusion Policy's ``1 - (1 + step / ema_inv_gamma)^-ema_power``)."""

    steps: int = 100_000
    batch_size: int = 64
    lr: float = 1e-4
    warmup_steps: int = 500
    weight_decay: float = 0.0
    grad_clip_norm: float = 1.0
    ema_max_decay: float = 0.9999
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 5000
    keep_checkpoints: int = 2
    num_workers: int = 0
    num_threads: int = 0
    # Read every sample's images / point cloud into memory before training (the samples are
    # the same; see ``homer_policy.data.readers``), instead of from zarr in each batch.
    preload_data: bool = False
    # Accelerate's autocast: the weights, their gradients, the optimiser and the EMA stay float32.
    mixed_precision: Literal["no", "fp16", "bf16"] = "no"
    # Convolution weights (and so activations) in channels-last (NHWC) memory layout, which
    # oneDNN's CPU convolutions and cuDNN's tensor cores run faster; the results are the same
    # up to float rounding, and checkpoints are written in the standard layout either way.
    channels_last: bool = False

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("steps and batch_size must be >= 1")
        if self.warmup_steps < 0:
            raise ValueError("warmup_steps must be >= 0")
        if not 0.0 <= self.ema_max_decay < 1.0:
            raise ValueError("ema_max_decay must be in [0, 1)")


# HoMeR-Cond's robustness augmentations (``augmentations=False``, the "NoAugs" ablation, turns them off).
COND_DROP_RGB_PROB = 0.5
COND_DISTRACTOR_PROB = 0.5
COND_HUE_ROTATION_PROB_CPU = 0.5
COND_POINT_SURFACE_M_CPU = 0.03
COND_POINT_NOISE_M_CPU = 0.005


def keypose_preset(name: str, conditioned: bool = False, augmentations: bool = True) -> KeyposeConfig:
    """Keypose model preset; ``conditioned`` for HoMeR-Cond, with its augmentations unless
    ``augmentations`` is False (the NoAugs ablation).

    ``paper``: 1024 points, 6 layers, 512-dim, 8 heads, dropout 0.1 on activations and on the
    attention weights. ``cpu``: 512 points (a random subset of the stored 1024), 4 layers,
    128-dim, 4 heads, dropout 0.1 on activations only: on a CPU the Bernoulli masks of the
    (B, H, N, N) attention weights cost a large share of a training step.

    HoMeR-Cond's augmentations in both presets: the paper's RGB drop and distractor clusters,
    each with probability 0.5. ``cpu`` adds three that make the keypose follow the object, not
    its colour or the exact point given: a hue rotation of the cloud in half the samples that
    get the map (``cond_hue_rotation_prob``); the conditioning point a keypoint model gives, i.e. the
    dataset's prompted point of the sample's step (``cond_point_prompted``, stored by ``homer
    keypoints annotate``), else one of the object's own cloud points within 3 cm of the
    annotation (``cond_point_surface_m``: the visible faces of a 4 cm cube and hardly any
    floor); then 5 mm of Gaussian noise on that point (``cond_point_noise_m``).
    """
    _check_preset(name)
    config = (
        KeyposeConfig()
        if name == "paper"
        else KeyposeConfig(
            num_points=512, hidden_dim=128, num_layers=4, num_heads=4, dropout=0.1, attention_dropout=0.0
        )
    )
    if not conditioned:
        return config
    return dataclasses.replace(
        config,
        conditioned=True,
        drop_rgb_prob=COND_DROP_RGB_PROB if augmentations else 0.0,
        distractor_prob=COND_DISTRACTOR_PROB if augmentations else 0.0,
        cond_hue_rotation_prob=COND_HUE_ROTATION_PROB_CPU if augmentations and name == "cpu" else 0.0,
        cond_point_surface_m=COND_POINT_SURFACE_M_CPU if augmentations and name == "cpu" else 0.0,
        cond_point_noise_m=COND_POINT_NOISE_M_CPU if augmentations and name == "cpu" else 0.0,
        cond_point_prompted=augmentations and name == "cpu",
    )


def dense_preset(name: str, cameras: tuple[str, ...] = ("base1", "base2", "wrist")) -> DenseConfig:
    """Dense model preset.

    ``paper``: ``DenseConfig``'s defaults. ``cpu``: frames resized to 72x72 and cropped to
    64x64; ResNet-18 at width 16 (channels 16/32/64/128) without the stem max-pool, so that the
    last feature map is 4x4 rather than 2x2, and a 32-keypoint spatial softmax to 64 features
    per camera; UNet down dims (64, 128), step embedding 64, mode head 128; half the training
    samples hue-rotated (``hue_rotation_prob``) and no world x, y in the condition
    (``proprio_world_xy``); 10 DDIM steps and one sample per chunk at inference. 4 of the 16
    predicted actions are executed before predicting again (the paper executes 8): re-planning
    sooner lets the grasp close at the object's height rather than on the way down to it.
    """
    _check_preset(name)
    if name == "paper":
        return DenseConfig(cameras=tuple(cameras))
    return DenseConfig(
        cameras=tuple(cameras),
        resize_hw=(72, 72),
        crop_hw=(64, 64),
        resnet_width=16,
        resnet_stem_pool=False,
        spatial_softmax_keypoints=32,
        image_feature_dim=64,
        unet_down_dims=(64, 128),
        execute_steps=4,
        hue_rotation_prob=0.5,
        proprio_world_xy=False,
        step_embed_dim=64,
        mode_head_hidden=128,
    )


def train_preset(name: str, policy: PolicyKind) -> TrainConfig:
    """Training preset of ``policy`` ("keypose" or "dense").

    ``paper``: batch 64, 500 warmup steps, 4 DataLoader workers, for a GPU; keypose 100k steps,
    dense 200k steps with weight decay 1e-6.

    ``cpu``, sized for 20 demonstrations on a 2-core CPU:

    - keypose: batch 16, 700 steps, lr 3e-4 after 50 warmup steps, point clouds preloaded into
      memory (``preload_data``);
    - dense: batch 32, 6000 steps, lr 3e-4 after 100 warmup steps, weight decay 1e-6, images
      preloaded and no DataLoader worker, so that both cores compute rather than one decoding
      zarr chunks; bf16 autocast with channels-last convolutions where the CPU has native bf16
      (AVX512-BF16 or AMX, :func:`homer_policy.train.precision.native_bf16_cpu`), float32 in
      the default layout elsewhere (channels-last alone is slower there).

    The step counts are the same on every machine, so that one command trains the same model
    everywhere (up to its number format); where the CPU lacks native bf16 the dense training
    takes about twice as long (docs/experiments.md has the timings).
    """
    _check_preset(name)
    if policy not in ("keypose", "dense"):
        raise ValueError(f"policy must be 'keypose' or 'dense', got {policy!r}")
    if name == "paper":
        if policy == "keypose":
            return TrainConfig(steps=100_000, batch_size=64, warmup_steps=500, weight_decay=0.0, num_workers=4)
        return TrainConfig(steps=200_000, batch_size=64, warmup_steps=500, weight_decay=1e-6, num_workers=4)
    if policy == "keypose":
        return TrainConfig(
            steps=700,
            batch_size=16,
            lr=3e-4,
            warmup_steps=50,
            checkpoint_every=250,
            log_every=25,
            num_workers=0,
            preload_data=True,
        )
    bf16 = precision.native_bf16_cpu()
    return TrainConfig(
        steps=6000,
        batch_size=32,
        lr=3e-4,
        warmup_steps=100,
        weight_decay=1e-6,
        checkpoint_every=500,
        log_every=25,
        num_workers=0,
        preload_data=True,
        mixed_precision="bf16" if bf16 else "no",
        channels_last=bf16,
    )


def _check_preset(name: str) -> None:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")


def config_to_json(config: Any) -> dict[str, Any]:
    """A config dataclass as a JSON-ready dict (tuples become lists)."""
    return dataclasses.asdict(config)


def config_from_json(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild ``cls`` from :func:`config_to_json` output; unknown keys are an error, tuple
    fields get their tuples back."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(values) - set(names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {sorted(unknown)}")
    fixed: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, list):
            value = tuple(value)
        fixed[key] = value
    return cls(**fixed)


__all__ = [
    "PRESETS",
    "KeyposeConfig",
    "DenseConfig",
    "TrainConfig",
    "keypose_preset",
    "dense_preset",
    "train_preset",
    "config_to_json",
    "config_from_json",
]
