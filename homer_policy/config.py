"""Typed configurations of HoMeR's learned policies and their training, with named presets.

Three dataclasses, all plain JSON-serialisable values so that a checkpoint's ``config.json``
holds the whole configuration:

- :class:`KeyposeConfig`: the point-cloud keypose Transformer (HoMeR and HoMeR-Cond) and its
  training augmentations;
- :class:`DenseConfig`: the Diffusion-Policy dense policy (ResNet-18/GroupNorm image encoders,
  conditional 1D UNet, DDPM training / DDIM sampling);
- :class:`TrainConfig`: optimiser, schedule, EMA, batch, steps, checkpoints.

Presets (:func:`keypose_preset`, :func:`dense_preset`, :func:`train_preset`):

``paper``
    The sizes of the HoMeR paper, for a GPU: keypose 1024 points, 6 layers, 512-dim, 8 heads,
    dropout 0.1; dense ResNet-18 (width 64) per camera with spatial softmax, UNet down dims
    (256, 512, 1024), 100 DDPM steps; batch 64, lr 1e-4 cosine, EMA to 0.9999.
``cpu``
    Sized by measurement on the 2-core development machine (torch 2.13 CPU, 2 threads, the
    machine shared with other jobs) so that 20 demonstrations train in the budget
    (keypose <= 15 min, dense <= 20 min) -- see the docstrings of the preset functions for
    the numbers measured.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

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
    # object's visible surface, not its annotated centre (the colour backend: ~1.5 cm off in x, y
    # and 2 cm high on the 4 cm cube), so the policy must place the keypose from the object's
    # points near the given one rather than from the point itself.
    cond_point_noise_m: float = 0.0
    # HoMeR-Cond: with a radius > 0, the conditioning map's centre in training is one of the
    # sample's cloud points within this radius of the annotated salient point (uniformly; the
    # annotated point if there is none), before ``cond_point_noise_m``. A keypoint model points
    # at a pixel of the object, so the point it gives is on the surface the cameras see (the
    # colour backend: on average 1.4 cm toward the cameras and 1.9 cm above the 4 cm cube's
    # centre); trained on centres only, the keypose followed the given point 1.1 cm toward the
    # cameras. 3 cm takes in the visible faces of the cube and hardly any floor.
    cond_point_surface_m: float = 0.0
    # HoMeR-Cond: centre the conditioning map in training on the point a keypoint backend gave
    # for the episode's prompt in the sample's own observation (``prompted_point``, written by
    # ``homer keypoints annotate``), then ``cond_point_noise_m``: the policy learns where the
    # keypose lies relative to the point the backend it will be run with really gives. Samples
    # without a prompted point fall back to ``cond_point_surface_m`` around the annotation.
    cond_point_prompted: bool = False

    def __post_init__(self) -> None:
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
    Modes (the mode after each action, 0 keypose / 1 dense / 2 terminate) come from a small
    MLP classification head on the same condition, one 3-way logit vector per step.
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

    def __post_init__(self) -> None:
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
    ``augmentations`` is False.

    ``cpu``: 512 points (random subset of the stored 1024), 4 layers, 128-dim, 4 heads, no
    attention-weight dropout. Measured on the 2-core machine, 2 torch threads, forward +
    backward + Adam: batch 8 0.34 s/step, batch 16 0.7 s/step (with attention dropout 0.1 the
    Bernoulli masks of the (B, H, N, N) weights were 37% of the step and batch 8 took 0.8 s);
    the paper size (6 x 512 over 1024 points) takes ~9 s/step at batch 8. Inference 20 ms on
    one thread (``homer bench policy``).

    HoMeR-Cond's augmentations: the paper's RGB drop and distractor clusters (each with
    probability 0.5) in both presets; ``cpu`` adds the hue rotation of conditioned samples
    (``cond_hue_rotation_prob`` 0.5) and the conditioning point a keypoint model gives: the
    dataset's prompted point of the sample's step (``cond_point_prompted``, stored by ``homer
    keypoints annotate``), else one of the object's own cloud points within 3 cm of the
    annotation (``cond_point_surface_m``), plus 5 mm of noise (``cond_point_noise_m``).
    Measured on 20 held-out scenes each, mean x-y distance of the predicted keypose from the
    named cube's centre: the first cpu HoMeR-Cond (neither) given the red cube's true centre,
    4.4 cm (the offsets it predicts from red points it never saw are off); with the hue
    rotation 3.1 cm. With the hue rotation, on the green cube: 2.1 cm
    given the true centre, 3.1 cm given the colour backend's surface point, 1.6 cm given no
    point at all -- the conditioning point's own error carried into the keypose. Weaker paper
    augmentations were tried for ``cpu`` (RGB drop and distractors at 0.2, no point noise): with
    the 4000-step dense policy and the colour backend's point, cube 11/20 and red 13/20, against
    14/20 and 13/20 with 1.5 cm of Gaussian noise around the centre instead of the surface
    point. With the surface point (this preset), `homer benchmark generalization`: cube 14,
    size 13, distractors 18, red 18 of 20. The keypose still follows the given point: with the
    colour backend's point (1.4 cm toward the cameras and 1.9 cm above the cube's centre on
    average) its x is 3.0 cm short of the centre, with the true centre 1.9 cm (the
    demonstrations' pre-grasps: 1.9 cm), as for the preset before and for NoAugs. Trained on
    the colour backend's own points instead (``cond_point_prompted``; the 20 demonstrations'
    343 keypose steps: 340 located, on average 1.2 cm toward the cameras and 1.9 cm above the
    annotation), it lands 2.3 cm short given that backend's point. With the same dense policy
    the benchmark gave cube 19, size 12, distractors 20, red 16 of 20 (two torch threads, no
    gripper latch; the surface-point preset: 14, 13, 18, 18), and 19, 15, 20, 17 with the
    agent's gripper latch (``AgentConfig.gripper_latch``, one thread).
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

    ``cpu``: 128x128 frames resized to 72x72 and cropped to 64x64, ResNet-18 at width 16
    (channels 16/32/64/128, no stem max-pool so the last feature map is 4x4 rather than 2x2)
    with a 32-keypoint spatial softmax to 64 features per camera,
    UNet down dims (64, 128), 10 DDIM steps at inference, one sample per chunk; 4 of the 16
    predicted actions executed before predicting again (the paper executes 8).
    Measured with the first cpu checkpoints on 12 held-out ``cube`` seeds (oracle salient
    point): executing 8 open-loop steps, the chunk's close came while the fingers were still up
    to 5 cm above the cube centre and 5/12 episodes succeeded; re-planning after 4 closed at the
    cube's height and 8/12 succeeded. Averaging 8 samples and executing 3 (``inference_samples``,
    ``execute_steps``) took the shipped checkpoint from 72 to 85 of 100 held-out ``cube_size``
    episodes but a second training seed's from 58 to 53, so the preset keeps one sample and 4.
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

    ``paper``: batch 64, 100k (keypose) / 200k (dense) steps on a GPU.

    ``cpu`` -- measured on the 2-core development machine (torch 2.13 CPU, 2 threads, other
    jobs sharing it) with ``homer train`` on 20 ``cube`` demonstrations from ``homer collect``
    (81 keypose samples, 490 dense samples):

    - keypose: batch 16, 700 steps, point clouds preloaded into memory: 1.49 steps/s on the
      idle machine (1.37 reading them from zarr in a DataLoader worker) -> 8 min. The loss
      reaches 0.43 (from 9) by step 60.
    - dense: batch 32, 6000 steps, images preloaded (69 MiB for 490 samples), no DataLoader
      worker, so both cores compute; bf16 autocast where the CPU has native bf16 (AVX512-BF16
      or AMX, :func:`homer_policy.train.precision.native_bf16_cpu`; float32 elsewhere) and
      channels-last convolutions. A step at batch 32 on 2 threads: 0.22 s in float32, 0.21 s
      channels-last, 0.16 s both (5.2-5.8 steps/s in ``homer train``, 3.9 before): 6000 steps
      in 1153 s of training (19.2 min), where 4000 float32 steps took 1037 s. Reading a
      batch's 96 frames from zarr took 0.23 s, as long as a float32 2-thread step; with the
      reads in a worker on the other core the step ran on one thread at 2.6 steps/s. Measured
      with the HoMeR-Cond keypose (evaluated on one thread): on the 20 benchmark seeds per Cube
      variant (cube / size / distractors / red) 19/15/20/17 with 4000 float32 steps and
      19/16/19/17 with these 6000; on 100 held-out episodes 87/65/82/74 and 97/75/91/90 (8000
      float32 steps, 34 min, had given 97 and 71 on the first two). Those are training seed 0's;
      seeds 1 and 2 of the same 6000 steps give 82/56/84/67 and 81/52/77/65 of 100.

    The budgets (keypose <= 15 min, dense <= 20) hold on that machine (an Intel CPU with AMX),
    not on every 2-core one. On an AMD EPYC without AVX-512 (``homer bench policy --presets
    cpu``, 2 threads): keypose 0.71 steps/s (700 steps: 16 min); dense float32 3.08 steps/s in
    the default layout and 2.63 channels-last, hence channels-last only with bf16; ``homer
    train dense --preset cpu`` there ran 6000 steps in 2196 s (37 min, 2.73 steps/s). The step
    counts stay the same everywhere, so that one command trains the same model on every machine
    (up to its number format).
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
    from homer_policy.train.precision import native_bf16_cpu

    bf16 = native_bf16_cpu()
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
