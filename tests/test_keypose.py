"""The keypose policy: saliency targets, offsets convention, losses, HoMeR-Cond masking,
augmentations, inference, and a tiny model overfitting real training steps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from homer_client.geometry import quat_angle_between

from homer_policy.config import KeyposeConfig, TrainConfig
from homer_policy.keypose import augment
from homer_policy.keypose.loss import KeyposeBatch, keypose_loss
from homer_policy.keypose.model import KeyposeOutput, KeyposeTransformer, topk_position
from homer_policy.keypose.policy import KeyposePolicy
from homer_policy.keypose.saliency import conditioning_map, soft_saliency_target
from homer_policy.keypose.synthetic import keypose_samples
from homer_policy.keypose.training import KeyposeTraining
from homer_policy.normalize import PointNormalizer
from homer_policy.train.loop import train

torch.set_num_threads(1)

TINY = KeyposeConfig(
    num_points=64, hidden_dim=32, num_layers=2, num_heads=2, dropout=0.0, attention_dropout=0.0, top_k=4
)


def hand_cloud() -> tuple[torch.Tensor, torch.Tensor]:
    """Five points on the x axis at 0, 1, 2, 3, 10 cm and a salient point at x = 1.2 cm."""
    points = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [0.10, 0, 0]]])
    salient = torch.tensor([[0.012, 0.0, 0.0]])
    return points, salient


def test_soft_target_sums_to_one_and_peaks_at_nearest_point() -> None:
    points, salient = hand_cloud()
    target = soft_saliency_target(points, salient, radius=0.02)
    assert torch.allclose(target.sum(dim=1), torch.ones(1))
    assert int(target.argmax()) == 1  # nearest point, 2 mm away
    # max(0, 1 - d / r) before normalisation: d = 12, 2, 8, 18, 88 mm, r = 20 mm
    raw = torch.tensor([1 - 12 / 20, 1 - 2 / 20, 1 - 8 / 20, 1 - 18 / 20, 0.0])
    assert torch.allclose(target[0], raw / raw.sum(), atol=1e-6)
    assert float(target[0, 4]) == 0.0


def test_soft_target_falls_back_to_nearest_point() -> None:
    points, _ = hand_cloud()
    far = torch.tensor([[0.2, 0.0, 0.0]])
    target = soft_saliency_target(points, far, radius=0.02)
    assert torch.equal(target[0], torch.tensor([0.0, 0, 0, 0, 1]))


def test_conditioning_map_is_gaussian_of_distance() -> None:
    points, salient = hand_cloud()
    cond = conditioning_map(points, salient, sigma=0.05)
    d = torch.linalg.vector_norm(points - salient[:, None], dim=-1)
    assert torch.allclose(cond, torch.exp(-(d**2) / 0.05**2))
    assert int(cond.argmax()) == 1


def test_topk_of_point_plus_ground_truth_offset_lands_on_target() -> None:
    points, salient = hand_cloud()
    target_position = torch.tensor([[0.011, 0.05, 0.02]])
    offsets = target_position[:, None, :] - points  # the convention: target = point + offset
    saliency = soft_saliency_target(points, salient, radius=0.02)
    position, index = topk_position(points, offsets, saliency, k=2)
    assert torch.allclose(position, target_position, atol=1e-7)
    assert sorted(index[0].tolist()) == [1, 2]  # the two most salient points


def _batch_from_truth(points: torch.Tensor, salient: torch.Tensor, target_position: torch.Tensor) -> KeyposeBatch:
    batch = points.shape[0]
    return KeyposeBatch(
        points=torch.cat([points, torch.full_like(points, 0.5)], dim=-1),
        proprio=torch.zeros(batch, 8),
        salient_point=salient,
        target_position=target_position,
        target_quaternion=torch.tensor([[0.0, 1.0, 0.0, 0.0]]).expand(batch, 4),
        target_gripper=torch.ones(batch),
        next_mode=torch.ones(batch, dtype=torch.int64),
        saliency_supervised=torch.ones(batch),
    )


def test_loss_terms_vanish_at_ground_truth_and_quaternion_sign_is_free() -> None:
    points, salient = hand_cloud()
    target_position = torch.tensor([[0.011, 0.05, 0.02]])
    batch = _batch_from_truth(points, salient, target_position)
    target = soft_saliency_target(points, salient, 0.02)
    perfect = KeyposeOutput(
        saliency_logits=torch.log(target.clamp(min=1e-30)),
        offsets=target_position[:, None, :] - points,
        quaternion=torch.tensor([[0.0, -2.0, 0.0, 0.0]]),  # -q, unnormalised: the same rotation
        gripper_logit=torch.tensor([30.0]),
        mode_logits=torch.tensor([[-30.0, 30.0, -30.0]]),
    )
    total, terms = keypose_loss(perfect, batch, radius_n=0.02)
    assert float(total) < 1e-5, terms
    wrong = dataclasses.replace(perfect, offsets=perfect.offsets + 0.1, quaternion=torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    _, bad_terms = keypose_loss(wrong, batch, radius_n=0.02)
    assert bad_terms["offset"] > 0.01 and bad_terms["orientation"] > 0.1


def test_conditioned_half_gets_no_saliency_gradient() -> None:
    points, salient = hand_cloud()
    points, salient = points.repeat(2, 1, 1), salient.repeat(2, 1)
    batch = _batch_from_truth(points, salient, torch.tensor([[0.0, 0.0, 0.05]]).repeat(2, 1))
    batch.saliency_supervised = torch.tensor([0.0, 1.0])  # sample 0 conditioned (map given)
    logits = torch.randn(2, 5, requires_grad=True)
    output = KeyposeOutput(
        logits, torch.zeros(2, 5, 3), torch.tensor([[1.0, 0, 0, 0]]).repeat(2, 1), torch.zeros(2), torch.zeros(2, 3)
    )
    total, terms = keypose_loss(output, batch, radius_n=0.02)
    total.backward()
    assert torch.count_nonzero(logits.grad[0]) == 0
    assert torch.count_nonzero(logits.grad[1]) > 0
    # and the loss does not depend on the conditioned sample's logits
    shuffled = KeyposeOutput(torch.stack([torch.randn(5), logits[1].detach()]), *dataclasses.astuple(output)[1:])
    assert keypose_loss(shuffled, batch, 0.02)[1]["saliency"] == pytest.approx(terms["saliency"], rel=1e-6)


def test_cond_collate_masks_and_saliency_head_gets_no_gradient_when_all_given() -> None:
    data = keypose_samples(6, seed=3, num_points=128)
    cfg = dataclasses.replace(TINY, conditioned=True, cond_given_prob=1.0)
    task = KeyposeTraining.from_dataset(cfg, data)
    batch = task.collate(data, np.random.default_rng(0), train=True)
    assert batch.points.shape == (6, 64, 7)
    assert torch.all(batch.saliency_supervised == 0) and float(batch.points[..., 6].max()) > 0.5
    model = KeyposeTransformer(cfg)
    loss, _ = task.loss(model, batch)
    loss.backward()
    assert model.saliency_head.weight.grad is None or torch.count_nonzero(model.saliency_head.weight.grad) == 0
    assert torch.count_nonzero(model.offset_head.weight.grad) > 0
    # the other half: map zeroed, saliency supervised
    task_free = KeyposeTraining(dataclasses.replace(cfg, cond_given_prob=0.0), task.normalizer)
    free = task_free.collate(data, np.random.default_rng(0), train=True)
    assert torch.all(free.saliency_supervised == 1) and torch.all(free.points[..., 6] == 0)


def test_translation_moves_cloud_salient_point_target_and_ee_together() -> None:
    data = keypose_samples(1, seed=4, num_points=128)
    cfg = dataclasses.replace(TINY, num_points=128, translate_aug_m=0.05)
    task = KeyposeTraining.from_dataset(cfg, data)
    plain = task.collate(data, np.random.default_rng(7), train=False)
    moved = task.collate(data, np.random.default_rng(7), train=True)
    shift = moved.salient_point - plain.salient_point
    assert float(shift.abs().max()) > 0
    assert float(shift.abs().max()) * task.normalizer.scale_m <= 0.025 + 1e-6
    assert torch.allclose(moved.target_position - plain.target_position, shift, atol=1e-6)
    assert torch.allclose(moved.proprio[:, :3] - plain.proprio[:, :3], shift, atol=1e-6)
    # clouds are random subsets; compare their means over the same rows by sorting is fragile,
    # so check the bounding box moved by the shift
    assert torch.allclose(
        moved.points[0, :, :3].min(0).values - plain.points[0, :, :3].min(0).values, shift[0], atol=0.05
    )


def test_distractors_and_rgb_drop() -> None:
    cloud = keypose_samples(1, seed=5)[0]["point_cloud"]
    salient = keypose_samples(1, seed=5)[0]["salient_point"]
    rng = np.random.default_rng(0)
    noisy = augment.add_distractors(
        cloud, salient, rng, max_clusters=3, cluster_points=24, cluster_radius_m=0.03, keep_out_m=0.06
    )
    near = np.linalg.norm(cloud[:, :3] - salient, axis=1) <= 0.06
    assert np.array_equal(noisy[near], cloud[near])
    changed = np.any(noisy != cloud, axis=1)
    assert 24 <= changed.sum() <= 72
    assert np.all(augment.drop_rgb(cloud)[:, 3:] == 0) and np.array_equal(augment.drop_rgb(cloud)[:, :3], cloud[:, :3])


def test_cond_hue_rotation_turns_colours_only_where_the_map_is_given() -> None:
    data = keypose_samples(8, seed=6, num_points=128)
    cfg = dataclasses.replace(TINY, num_points=128, conditioned=True, cond_hue_rotation_prob=1.0, translate_aug_m=0.0)
    task = KeyposeTraining.from_dataset(cfg, data)

    def colours(given_prob: float, hue_prob: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        t = KeyposeTraining(
            dataclasses.replace(cfg, cond_given_prob=given_prob, cond_hue_rotation_prob=hue_prob), task.normalizer
        )
        rotated = t.collate(data, np.random.default_rng(1), train=True)
        return rotated.points[..., 3:6], rotated.points[..., :3]

    # sample 0: its points are drawn before any augmentation, so both batches hold the same ones
    plain_rgb, plain_xyz = (x[0] for x in colours(1.0, hue_prob=0.0))
    rotated_rgb, rotated_xyz = (x[0] for x in colours(1.0))
    assert torch.equal(rotated_xyz, plain_xyz)  # the same points, only their colours turn
    assert not torch.allclose(rotated_rgb, plain_rgb)
    # the grey axis is kept: each point's mean intensity stays (up to clipping into [0, 1])
    inside = (rotated_rgb > 0).all(-1) & (rotated_rgb < 1).all(-1)
    torch.testing.assert_close(rotated_rgb.mean(-1)[inside], plain_rgb.mean(-1)[inside], atol=1e-5, rtol=0)
    # samples without the map keep their colours: they must still find the object by its colour
    unrotated_rgb, _ = colours(0.0)
    free_rgb, _ = colours(0.0, hue_prob=0.0)
    assert torch.equal(unrotated_rgb, free_rgb)


def _cond_batches(**changes: float) -> tuple[KeyposeTraining, KeyposeTraining, list, KeyposeBatch, KeyposeBatch]:
    """(plain task, task with ``changes``, samples, and their training batches from the same seed):
    4 samples that always get the conditioning map, no translation."""
    data = keypose_samples(4, seed=8, num_points=128)
    cfg = dataclasses.replace(TINY, num_points=128, conditioned=True, cond_given_prob=1.0, translate_aug_m=0.0)
    task = KeyposeTraining.from_dataset(cfg, data)
    changed_task = KeyposeTraining(dataclasses.replace(cfg, **changes), task.normalizer)
    plain = task.collate(data, np.random.default_rng(2), train=True)
    changed = changed_task.collate(data, np.random.default_rng(2), train=True)
    return task, changed_task, data, plain, changed


def test_cond_point_noise_moves_the_map_but_not_the_supervision() -> None:
    task, noisy_task, data, plain, noisy = _cond_batches(cond_point_noise_m=0.02)
    assert torch.equal(noisy.salient_point[0], plain.salient_point[0])
    assert torch.equal(noisy.points[0, :, :6], plain.points[0, :, :6])  # sample 0: the same points
    assert not torch.allclose(noisy.points[0, :, 6], plain.points[0, :, 6])  # ... under a moved map
    # the offsets are regressed where inference takes its top-k: around the point it was given
    assert torch.equal(plain.offset_point, plain.salient_point)
    assert not torch.allclose(noisy.offset_point[0], noisy.salient_point[0])
    evaluation = noisy_task.collate(data, np.random.default_rng(2), train=False)
    assert torch.equal(
        evaluation.points[..., 6], task.collate(data, np.random.default_rng(2), train=False).points[..., 6]
    )


def test_surface_point_near_picks_a_cloud_point_close_to_the_annotation() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.2, 0.2, size=(400, 3)).astype(np.float32)
    centre = np.array([0.01, -0.02, 0.03], np.float32)
    near = int(np.sum(np.linalg.norm(xyz - centre, axis=1) <= 0.08))
    picks = np.stack([augment.surface_point_near(xyz, centre, 0.08, rng) for _ in range(100)])
    rows = [np.flatnonzero((xyz == p).all(axis=1)) for p in picks]
    assert all(r.size == 1 for r in rows)  # always one of the cloud's own points ...
    assert np.all(np.linalg.norm(picks - centre, axis=1) <= 0.08)  # ... within the radius
    assert near > 5 and len({int(r[0]) for r in rows}) > near // 2  # drawn among them, not always the nearest
    far = np.array([5.0, 5.0, 5.0], np.float32)
    np.testing.assert_array_equal(augment.surface_point_near(xyz, far, 0.05, rng), far)  # none near: the point itself


def test_cond_surface_point_centres_the_map_on_a_cloud_point_and_keeps_the_supervision() -> None:
    task, _, _, plain, surface = _cond_batches(cond_point_surface_m=0.05)
    assert torch.equal(surface.salient_point, plain.salient_point)
    assert torch.equal(surface.points[0, :, :6], plain.points[0, :, :6])
    # the map of sample 0 peaks (value 1) on one of its own points, which lies within 5 cm of the annotation
    peak = int(torch.argmax(surface.points[0, :, 6]))
    assert float(surface.points[0, peak, 6]) == pytest.approx(1.0)
    torch.testing.assert_close(surface.offset_point[0], surface.points[0, peak, :3])
    distance_m = float(torch.linalg.norm(surface.offset_point[0] - surface.salient_point[0])) * task.normalizer.scale_m
    assert 0.0 < distance_m <= 0.05 + 1e-6


def test_cond_presets_carry_the_augmentations_and_noaugs_drops_them() -> None:
    from homer_policy.config import keypose_preset

    def augs(c):
        return (
            c.drop_rgb_prob,
            c.distractor_prob,
            c.cond_hue_rotation_prob,
            c.cond_point_surface_m,
            c.cond_point_noise_m,
        )

    cond = keypose_preset("cpu", conditioned=True)
    assert cond.conditioned and augs(cond) == (0.5, 0.5, 0.5, 0.03, 0.005)
    noaugs = keypose_preset("cpu", conditioned=True, augmentations=False)
    assert noaugs.conditioned and augs(noaugs) == (0, 0, 0, 0, 0)
    assert augs(keypose_preset("paper", conditioned=True)) == (0.5, 0.5, 0.0, 0.0, 0.0)  # the paper's own
    assert not keypose_preset("cpu").conditioned and keypose_preset("cpu").cond_hue_rotation_prob == 0.0


class _Oracle(torch.nn.Module):
    """Outputs the ground truth for a fixed normalised target, to check the inference maths."""

    def __init__(self, config: KeyposeConfig, target_n: torch.Tensor, salient_n: torch.Tensor) -> None:
        super().__init__()
        self.config = config
        self.target_n, self.salient_n = target_n, salient_n

    def forward(self, points: torch.Tensor, proprio: torch.Tensor) -> KeyposeOutput:
        xyz = points[..., :3]
        weights = soft_saliency_target(xyz, self.salient_n.expand(xyz.shape[0], 3), 0.1)
        return KeyposeOutput(
            saliency_logits=torch.log(weights.clamp(min=1e-30)),
            offsets=self.target_n - xyz,
            quaternion=torch.tensor([[-1.0, 1.0, 1.0, 1.0]]),
            gripper_logit=torch.tensor([2.0]),
            mode_logits=torch.tensor([[0.0, 3.0, 0.0]]),
        )


def test_policy_predict_recovers_target_with_ground_truth_outputs() -> None:
    sample = keypose_samples(1, seed=6)[0]
    normalizer = PointNormalizer(center_m=(0.5, 0.0, 0.4), scale_m=0.5)
    target_n = torch.from_numpy(normalizer.normalize(sample["target_position"]))
    salient_n = torch.from_numpy(normalizer.normalize(sample["salient_point"]))
    policy = KeyposePolicy(_Oracle(TINY, target_n, salient_n), normalizer)  # type: ignore[arg-type]
    prediction = policy.predict(sample["point_cloud"], sample["proprio"])
    assert np.allclose(prediction.position, sample["target_position"], atol=1e-5)
    assert np.allclose(prediction.quaternion, [0.5, -0.5, -0.5, -0.5])  # normalised, w >= 0
    assert prediction.next_mode == 1 and prediction.gripper == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert prediction.saliency.shape == (1024,) and prediction.saliency.sum() == pytest.approx(1.0)
    assert np.count_nonzero(prediction.saliency) <= TINY.num_points  # only the subset votes
    nearest = np.linalg.norm(sample["point_cloud"][:, :3] - sample["salient_point"], axis=1)
    assert nearest[int(prediction.saliency.argmax())] < 0.03


def test_model_shapes_and_bad_inputs() -> None:
    model = KeyposeTransformer(TINY)
    out = model(torch.randn(3, 50, 6), torch.randn(3, 8))
    assert out.saliency_logits.shape == (3, 50) and out.offsets.shape == (3, 50, 3)
    assert out.quaternion.shape == (3, 4) and out.gripper_logit.shape == (3,) and out.mode_logits.shape == (3, 3)
    with pytest.raises(ValueError, match="points must be"):
        model(torch.randn(3, 50, 7), torch.randn(3, 8))
    cond = KeyposeTransformer(dataclasses.replace(TINY, conditioned=True))
    assert cond(torch.randn(2, 50, 7), torch.randn(2, 8)).saliency_logits.shape == (2, 50)
    policy = KeyposePolicy(model, PointNormalizer((0.0, 0.0, 0.0), 1.0))
    with pytest.raises(ValueError, match="point_cloud must be"):
        policy.predict(np.zeros((10, 3)), np.zeros(8))
    with pytest.raises(ValueError, match="proprio must be"):
        policy.predict(np.zeros((10, 6)), np.zeros(7))
    with pytest.raises(ValueError, match="hidden_dim"):
        KeyposeConfig(hidden_dim=30, num_heads=4)


@pytest.mark.slow
def test_tiny_model_overfits_a_handful_of_samples(tmp_path) -> None:
    data = keypose_samples(4, seed=8, num_points=128)
    cfg = dataclasses.replace(TINY, hidden_dim=64, num_heads=4, translate_aug_m=0.0, salient_radius_m=0.05)
    task = KeyposeTraining.from_dataset(cfg, data)
    train_cfg = TrainConfig(
        steps=300, batch_size=4, lr=1e-3, warmup_steps=10, log_every=50, checkpoint_every=1000, num_threads=1
    )
    result = train(task, data, train_cfg, tmp_path / "run", progress=False)
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-10:])
    assert last < first / 10, (first, last)
    policy = KeyposePolicy.from_checkpoint(tmp_path / "run")
    errors = [
        np.linalg.norm(policy.predict(s["point_cloud"], s["proprio"]).position - s["target_position"]) for s in data
    ]
    assert max(errors) < 0.05, errors
    angle = quat_angle_between(
        policy.predict(data[0]["point_cloud"], data[0]["proprio"]).quaternion, data[0]["target_quaternion"]
    )
    assert angle < 0.5
