"""The dense policy: ResNet-18/GroupNorm encoder, FiLM UNet, DDPM/DDIM maths, inference,
and a tiny model overfitting real training steps."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from homer_policy.config import DenseConfig, TrainConfig, dense_preset
from homer_policy.dense.model import DenseDiffusionModel, rotate_hue
from homer_policy.dense.policy import DensePolicy
from homer_policy.dense.resnet import ResNet18Encoder
from homer_policy.dense.scheduler import DiffusionSchedule
from homer_policy.dense.synthetic import dense_samples
from homer_policy.dense.training import DenseTraining
from homer_policy.dense.unet import ConditionalUnet1D
from homer_policy.hue import hue_rotation_matrices
from homer_policy.normalize import RangeNormalizer
from homer_policy.train.loop import train

torch.set_num_threads(1)

TINY = DenseConfig(
    cameras=("base1", "wrist"),
    resize_hw=(36, 36),
    crop_hw=(32, 32),
    resnet_width=8,
    resnet_stem_pool=False,
    spatial_softmax_keypoints=8,
    image_feature_dim=16,
    unet_down_dims=(64, 128),
    step_embed_dim=32,
    mode_head_hidden=32,
    num_inference_steps=5,
)


def test_resnet18_has_groupnorm_and_the_18_layer_structure() -> None:
    encoder = ResNet18Encoder(width=8, feature_dim=20)
    assert encoder(torch.randn(2, 3, 64, 64)).shape == (2, 20)
    modules = list(encoder.modules())
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in modules)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in modules)
    convs = [m for m in modules if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
    assert len(convs) == 17  # stem + 8 blocks x 2 (+ the fc = 18 weight layers)
    pooled = ResNet18Encoder(width=8, feature_dim=20, pool="avg")
    assert pooled(torch.randn(1, 3, 64, 64)).shape == (1, 20)


def test_unet_shapes_and_film_conditioning() -> None:
    unet = ConditionalUnet1D(action_dim=7, global_cond_dim=10, step_embed_dim=16, down_dims=(32, 64, 128))
    x, k = torch.randn(2, 16, 7), torch.tensor([3, 50])
    cond = torch.randn(2, 10)
    out = unet(x, k, cond)
    assert out.shape == (2, 16, 7)
    assert not torch.allclose(out, unet(x, k, cond + 1.0))  # the condition matters
    assert not torch.allclose(out, unet(x, k + 20, cond))  # the diffusion step matters


def test_cosine_schedule_values_and_add_noise() -> None:
    schedule = DiffusionSchedule(100, "squaredcos_cap_v2")

    def alpha_bar(u: float) -> float:
        return math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2

    assert float(schedule.alphas_cumprod[0]) == pytest.approx(alpha_bar(0.01) / alpha_bar(0.0), rel=1e-5)
    assert float(schedule.alphas_cumprod[49]) == pytest.approx(alpha_bar(0.5) / alpha_bar(0.0), rel=1e-4)
    assert float(schedule.alphas_cumprod[-1]) < 1e-3
    x0, noise = torch.ones(2, 4, 7), torch.full((2, 4, 7), 2.0)
    noisy = schedule.add_noise(x0, noise, torch.tensor([0, 99]))
    a0, a99 = schedule.alphas_cumprod[0], schedule.alphas_cumprod[99]
    assert torch.allclose(noisy[0], a0.sqrt() + 2 * (1 - a0).sqrt())
    assert torch.allclose(noisy[1], a99.sqrt() + 2 * (1 - a99).sqrt())


def test_ddim_with_an_oracle_denoiser_recovers_the_sample() -> None:
    schedule = DiffusionSchedule(100)
    assert schedule.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    x0 = torch.rand(3, 16, 7) * 1.6 - 0.8
    abar = schedule.alphas_cumprod

    def oracle(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = abar[t].reshape(-1, 1, 1)
        return (x_t - a.sqrt() * x0) / (1 - a).sqrt()

    for steps in (1, 5, 10):
        sample = schedule.ddim_sample(oracle, tuple(x0.shape), steps, generator=torch.Generator().manual_seed(0))
        assert torch.allclose(sample, x0, atol=1e-4), steps


def test_random_crop_in_training_centre_crop_at_inference() -> None:
    model = DenseDiffusionModel(TINY)
    images = torch.from_numpy(np.stack([s["images"] for s in dense_samples(2, num_cameras=2)]))
    torch.manual_seed(0)
    a, b = model.preprocess(images, train=True), model.preprocess(images, train=True)
    assert a.shape == (2, 2, 3, 32, 32) and not torch.equal(a, b)
    assert torch.equal(model.preprocess(images, train=False), model.preprocess(images, train=False))
    assert float(a.min()) >= -1.0 and float(a.max()) <= 1.0
    with pytest.raises(ValueError, match="images must be"):
        model.preprocess(images[:, :1], train=False)


def test_hue_rotation_keeps_greys_and_saturation_and_turns_red_to_green() -> None:
    rotation = hue_rotation_matrices([0.0, 2 * math.pi / 3, 1.1])
    np.testing.assert_allclose(rotation[0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotation[1] @ [1.0, 0.0, 0.0], [0, 1, 0], atol=1e-12)
    grey = np.full(3, 0.4)
    for r in rotation:
        np.testing.assert_allclose(r @ grey, grey, atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    images = torch.rand(6, 2, 3, 8, 8)
    out = rotate_hue(images, prob=1.0)
    assert out.shape == images.shape and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    assert not torch.allclose(out, images)
    torch.testing.assert_close(rotate_hue(images, prob=0.0), images)


def test_hue_rotation_is_a_training_augmentation_only() -> None:
    model = DenseDiffusionModel(dataclasses.replace(TINY, hue_rotation_prob=1.0, crop_hw=(36, 36)))
    images = torch.from_numpy(np.stack([s["images"] for s in dense_samples(2, num_cameras=2)]))
    torch.manual_seed(0)
    plain = DenseDiffusionModel(dataclasses.replace(TINY, crop_hw=(36, 36))).preprocess(images, train=True)
    assert not torch.allclose(model.preprocess(images, train=True), plain)
    torch.testing.assert_close(model.preprocess(images, train=False), plain)


def test_condition_without_world_xy_ignores_the_end_effector_position() -> None:
    images = torch.from_numpy(np.stack([s["images"] for s in dense_samples(2, num_cameras=2)]))
    proprio = torch.rand(2, 8) * 2 - 1
    moved = proprio.clone()
    moved[:, :2] += 0.5
    blind = DenseDiffusionModel(dataclasses.replace(TINY, proprio_world_xy=False)).eval()
    seeing = DenseDiffusionModel(TINY).eval()
    torch.testing.assert_close(
        blind.condition(images, proprio, train=False), blind.condition(images, moved, train=False)
    )
    assert not torch.allclose(
        seeing.condition(images, proprio, train=False), seeing.condition(images, moved, train=False)
    )
    height = proprio.clone()
    height[:, 2] += 0.5  # the height still counts
    assert not torch.allclose(
        blind.condition(images, proprio, train=False), blind.condition(images, height, train=False)
    )


def test_policy_predict_unnormalises_and_checks_inputs() -> None:
    data = dense_samples(8, num_cameras=2)
    task = DenseTraining.from_dataset(TINY, data)
    policy = DensePolicy(task.build_model(), task.actions, task.proprio)
    prediction = policy.predict(data[0]["images"], data[0]["proprio"])
    assert prediction.actions.shape == (16, 7) and prediction.modes.shape == (16,)
    assert prediction.mode_probs.shape == (16, 3) and np.allclose(prediction.mode_probs.sum(-1), 1)
    low, high = np.asarray(task.actions.low), np.asarray(task.actions.high)
    span = np.maximum(high - low, 1e-4)
    assert np.all(prediction.actions >= low - 0.5 * span - 1e-6) and np.all(
        prediction.actions <= high + 0.5 * span + 1e-6
    )
    with pytest.raises(ValueError, match="images must be uint8"):
        policy.predict(data[0]["images"].astype(np.float32), data[0]["proprio"])
    with pytest.raises(ValueError, match="proprio must be"):
        policy.predict(data[0]["images"], np.zeros(7))


def test_inference_samples_average_that_many_chunks_of_one_observation() -> None:
    """A chunk with ``inference_samples`` S is the mean of the S chunks that one model samples
    for S copies of the observation from the same noise draws."""
    torch.manual_seed(0)
    single = DenseDiffusionModel(TINY).eval()
    averaged = DenseDiffusionModel(dataclasses.replace(TINY, inference_samples=4)).eval()
    averaged.load_state_dict(single.state_dict())
    data = dense_samples(2, num_cameras=2)
    images = torch.from_numpy(np.stack([d["images"] for d in data]))  # two observations
    proprio = torch.zeros(2, 8)
    with torch.no_grad():
        mean, mode_logits = averaged.sample(images, proprio, generator=torch.Generator().manual_seed(3))
        each, single_logits = single.sample(
            images.repeat_interleave(4, dim=0),
            proprio.repeat_interleave(4, dim=0),
            generator=torch.Generator().manual_seed(3),
        )
    assert mean.shape == (2, 16, 7) and mode_logits.shape == (2, 16, 3)
    torch.testing.assert_close(mean, each.reshape(2, 4, 16, 7).mean(dim=1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mode_logits, single_logits[::4], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(each[0], each[1])  # the four samples differ: the mean is not one of them
    with pytest.raises(ValueError, match="inference_samples must be >= 1"):
        dataclasses.replace(TINY, inference_samples=0)


def test_range_normalizer_round_trip_and_degenerate_dims() -> None:
    values = np.array([[0.0, 1.0, 5.0], [2.0, 3.0, 5.0]])
    norm = RangeNormalizer.fit(values)
    assert np.allclose(norm.normalize(values), [[-1, -1, 0], [1, 1, 0]])
    assert np.allclose(norm.denormalize(norm.normalize(values)), values)


def test_task_uses_dataset_stats_when_available() -> None:
    data = dense_samples(4, num_cameras=2)

    class WithStats(list):
        def stats(self) -> dict:
            return {
                "actions": {"min": np.full(7, -2.0), "max": np.full(7, 2.0)},
                "proprio": {"min": np.zeros(8), "max": np.ones(8)},
            }

    task = DenseTraining.from_dataset(TINY, WithStats(data))
    assert task.actions.low == (-2.0,) * 7


def test_cpu_preset_is_smaller_than_paper() -> None:
    cpu, paper = DenseDiffusionModel(dense_preset("cpu")), DenseDiffusionModel(dense_preset("paper"))
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(cpu) * 20 < count(paper)


@pytest.mark.slow
def test_tiny_model_overfits_a_handful_of_samples(tmp_path) -> None:
    data = dense_samples(4, seed=2, num_cameras=2, image_hw=(36, 36))
    task = DenseTraining.from_dataset(TINY, data)
    train_cfg = TrainConfig(
        steps=350, batch_size=4, lr=1e-3, warmup_steps=10, log_every=50, checkpoint_every=1000, num_threads=1
    )
    result = train(task, data, train_cfg, tmp_path / "run", progress=False)
    # the noise-prediction loss is noisy step to step (random diffusion step): average windows
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-50:])
    assert last < first / 10, (first, last)
    policy = DensePolicy.from_checkpoint(tmp_path / "run")
    prediction = policy.predict(data[0]["images"], data[0]["proprio"])
    assert np.array_equal(prediction.modes, data[0]["modes"])
    assert np.all(np.abs(prediction.actions[:, 2:6]) < 1e-3)  # dims that are constant 0 in the data
