"""Training: lr and EMA schedules, deterministic data order, bitwise resume, and ``homer train``
end to end on a real (tiny) dataset store."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from homer_client.geometry import yaw_to_quat

from homer.cli import main as homer_main
from homer_policy.checkpoint import CheckpointError, load_policy, load_tensors, read_config
from homer_policy.config import KeyposeConfig, TrainConfig, keypose_preset, train_preset
from homer_policy.dense.policy import DensePolicy
from homer_policy.keypose.policy import KeyposePolicy
from homer_policy.keypose.synthetic import keypose_samples
from homer_policy.keypose.training import KeyposeTraining
from homer_policy.train import cli as train_cli
from homer_policy.train.cli import DenseTrainConfig, KeyposeTrainConfig, TrainRunConfig
from homer_policy.train.ema import EMA, ema_decay
from homer_policy.train.loop import batch_indices, latest_checkpoint, train
from homer_policy.train.schedule import cosine_with_warmup

torch.set_num_threads(1)

TINY = KeyposeConfig(
    num_points=48, hidden_dim=32, num_layers=2, num_heads=2, dropout=0.1, attention_dropout=0.1, top_k=4
)


def test_cosine_with_warmup_at_known_steps() -> None:
    lr = lambda s: cosine_with_warmup(s, 1e-4, 10, 110)  # noqa: E731
    assert lr(0) == 0.0
    assert lr(5) == pytest.approx(5e-5)
    assert lr(10) == pytest.approx(1e-4)
    assert lr(60) == pytest.approx(5e-5)
    assert lr(35) == pytest.approx(1e-4 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert lr(110) == pytest.approx(0.0, abs=1e-12) and lr(500) == pytest.approx(0.0, abs=1e-12)
    assert cosine_with_warmup(0, 1.0, 0, 10) == 1.0


def test_ema_decay_at_known_steps_and_update_rule() -> None:
    assert ema_decay(0) == 0.0
    assert ema_decay(1) == pytest.approx(1 - 2**-0.75)
    assert ema_decay(10) == pytest.approx(1 - 11**-0.75)
    assert ema_decay(9999) == pytest.approx(0.999, abs=1e-6)
    assert ema_decay(10**7) == 0.9999
    model = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        model.weight.fill_(2.0)
    ema = EMA(model)
    assert ema.update(model) == 0.0 and float(ema.shadow["weight"]) == 2.0  # first update copies
    with torch.no_grad():
        model.weight.fill_(4.0)
    decay = ema.update(model)
    assert float(ema.shadow["weight"]) == pytest.approx(decay * 2.0 + (1 - decay) * 4.0)


def test_batch_indices_are_seeded_epoch_permutations() -> None:
    epoch = [i for step in range(5) for i in batch_indices(10, 2, seed=3, step=step)]
    assert sorted(epoch) == list(range(10))
    assert batch_indices(10, 4, 3, 2)[:2] == epoch[8:10]  # steps cross epoch boundaries
    assert batch_indices(10, 10, seed=4, step=0) != batch_indices(10, 10, seed=3, step=0)
    assert batch_indices(3, 7, 0, 0).count(0) >= 2  # more samples than the dataset: next epochs


def _train_cfg(**kw) -> TrainConfig:
    return TrainConfig(
        **{
            "steps": 6,
            "batch_size": 3,
            "lr": 1e-3,
            "warmup_steps": 2,
            "log_every": 1,
            "checkpoint_every": 3,
            "num_threads": 1,
            **kw,
        }
    )


def test_resume_continues_step_count_and_reproduces_the_loss_curve(tmp_path: Path) -> None:
    data = keypose_samples(5, seed=0, num_points=100)
    cfg = dataclasses.replace(TINY, conditioned=True, drop_rgb_prob=0.5, distractor_prob=0.5)
    task = KeyposeTraining.from_dataset(cfg, data)
    straight = train(task, data, _train_cfg(), tmp_path / "run", progress=False)
    assert straight.step == 6 and len(straight.losses) == 6
    final_ema = load_tensors(tmp_path / "run" / "model.safetensors")

    # simulate a crash after the step-3 checkpoint: drop what came later
    shutil.rmtree(tmp_path / "run" / "checkpoints" / "step_0000006")
    assert latest_checkpoint(tmp_path / "run").name == "step_0000003"
    with pytest.raises(CheckpointError, match="--resume"):
        train(task, data, _train_cfg(), tmp_path / "run", progress=False)
    resumed = train(task, data, _train_cfg(), tmp_path / "run", resume=True, progress=False)
    assert resumed.start_step == 3 and resumed.step == 6
    assert resumed.losses == straight.losses[3:]  # bitwise
    again = load_tensors(tmp_path / "run" / "model.safetensors")
    assert all(torch.equal(final_ema[k], again[k]) for k in final_ema)
    steps = [json.loads(line)["step"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5, 6]
    meta = read_config(tmp_path / "run")
    assert meta["step"] == 6 and meta["ema_updates"] == 6 and meta["policy"] == "keypose"
    assert meta["normalization"]["points"]["scale_m"] > 0 and meta["train_config"]["steps"] == 6
    # a different seed is a different run, not a resumable one
    with pytest.raises(CheckpointError, match="seed"):
        train(task, data, _train_cfg(steps=8, seed=1), tmp_path / "run", resume=True, progress=False)


def test_seed_makes_runs_repeatable(tmp_path: Path) -> None:
    data = keypose_samples(4, seed=2, num_points=100)
    task = KeyposeTraining.from_dataset(TINY, data)
    a = train(task, data, _train_cfg(steps=3), tmp_path / "a", progress=False)
    b = train(task, data, _train_cfg(steps=3), tmp_path / "b", progress=False)
    c = train(task, data, _train_cfg(steps=3, seed=5), tmp_path / "c", progress=False)
    assert a.losses == b.losses and a.losses != c.losses


def test_train_gives_torch_its_thread_count_back(tmp_path: Path) -> None:
    data = keypose_samples(3, seed=2, num_points=100)
    task = KeyposeTraining.from_dataset(TINY, data)
    torch.set_num_threads(2)
    try:
        train(task, data, _train_cfg(steps=1, num_threads=1), tmp_path / "run", progress=False)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)


def test_presets_respect_the_cpu_budget_shape() -> None:
    cpu, paper = keypose_preset("cpu"), keypose_preset("paper")
    assert (paper.num_points, paper.num_layers, paper.hidden_dim, paper.num_heads) == (1024, 6, 512, 8)
    assert cpu.num_points == 512 and cpu.hidden_dim < paper.hidden_dim
    assert train_preset("paper", "keypose").batch_size == 64 and train_preset("paper", "dense").weight_decay > 0
    with pytest.raises(ValueError, match="unknown preset"):
        keypose_preset("gpu")


def test_the_cpu_dense_preset_uses_bf16_only_where_the_cpu_has_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import homer_policy.train.precision as precision

    for native, expected in ((True, "bf16"), (False, "no")):
        monkeypatch.setattr(precision, "native_bf16_cpu", lambda native=native: native)
        dense = train_preset("cpu", "dense")
        assert dense.mixed_precision == expected and dense.channels_last == native  # channels-last paid only with bf16
        assert train_preset("cpu", "keypose").mixed_precision == "no"  # the Transformer preset stays float32
    assert train_preset("paper", "dense").mixed_precision == "no" and not train_preset("paper", "dense").channels_last
    assert isinstance(precision.native_bf16_cpu(), bool)


def test_channels_last_bf16_dense_training_matches_and_saves_standard_tensors(tmp_path: Path) -> None:
    """channels_last changes the memory layout, not the result: the first losses agree with the
    standard layout's; with bf16 autocast on top the run trains, resumes where it stopped, and its
    checkpoint (written in the standard layout) loads and predicts."""
    from homer_policy.dense.synthetic import dense_samples
    from homer_policy.dense.training import DenseTraining
    from homer_policy.tiny import DENSE

    data = dense_samples(6, seed=0, num_cameras=len(DENSE.cameras), image_hw=(40, 48))
    task = DenseTraining.from_dataset(DENSE, data)
    standard = train(task, data, _train_cfg(steps=3), tmp_path / "standard", progress=False)
    nhwc = train(task, data, _train_cfg(steps=3, channels_last=True), tmp_path / "nhwc", progress=False)
    # Before any update only the summation order differs; after it Adam's normalised steps amplify
    # rounding differences, which depend on the CPU's kernels (AVX2, AVX-512, AMX).
    assert nhwc.losses[0] == pytest.approx(standard.losses[0], rel=1e-5)
    np.testing.assert_allclose(nhwc.losses, standard.losses, rtol=1e-2)

    cfg = _train_cfg(channels_last=True, mixed_precision="bf16")
    straight = train(task, data, cfg, tmp_path / "bf16", progress=False)
    assert all(math.isfinite(x) for x in straight.losses)
    # the same weights and batch before the first update: bf16 rounds differently, and not by much
    assert straight.losses[0] != standard.losses[0] and straight.losses[0] == pytest.approx(
        standard.losses[0], rel=0.05
    )
    shutil.rmtree(tmp_path / "bf16" / "checkpoints" / "step_0000006")
    resumed = train(task, data, cfg, tmp_path / "bf16", resume=True, progress=False)
    np.testing.assert_allclose(resumed.losses, straight.losses[3:], rtol=1e-5)  # a wrong resume is far off
    weights = load_tensors(tmp_path / "bf16" / "model.safetensors")
    assert all(t.dtype == torch.float32 for t in weights.values() if t.is_floating_point())
    assert read_config(tmp_path / "bf16")["train_config"]["mixed_precision"] == "bf16"
    policy = load_policy(tmp_path / "bf16")
    chunk = policy.predict(data[0]["images"], data[0]["proprio"])
    assert chunk.actions.shape == (DENSE.horizon, 7) and np.isfinite(chunk.actions).all()


def write_tiny_store(path: Path) -> None:
    """One real dataset store: 2 episodes of 14 steps (keypose, dense, keypose segments)."""
    from homer_policy.data.store import DatasetWriter

    cams, (H, W), N = ("base1", "base2", "wrist"), (24, 32), 64
    writer = DatasetWriter(path, cameras=cams, image_size=(H, W), num_points=N)
    rng = np.random.default_rng(0)
    for episode in range(2):
        with writer.episode(task="cube", seed=episode) as ep:
            for t in range(14):
                mode, segment = ("keypose", 0) if t < 4 else ("dense", 1) if t < 10 else ("keypose", 2)
                pose = np.r_[0.5 + 0.01 * t, 0.0, 0.8, yaw_to_quat(0.02 * t)]
                obs = {
                    "rgb": {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in cams},
                    "depth": {c: np.ones((H, W), np.float32) for c in cams},
                    "intrinsics": {c: np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]) for c in cams},
                    "world_from_camera": {c: np.eye(4) for c in cams},
                    "point_cloud": np.column_stack([rng.uniform(0, 1, (N, 3)), rng.uniform(0, 1, (N, 3))]).astype(
                        np.float32
                    ),
                    "ee_pose_world": pose,
                    "ee_pose_base": pose,
                    "gripper_opening": 0.0,
                    "base_pose": np.zeros(3),
                    "q": np.zeros(10),
                }
                action = {
                    "ee_target_world": pose + np.r_[0.01, 0, 0, 0, 0, 0, 0],
                    "gripper": float(t > 8),
                    "mode": mode,
                    "segment": segment,
                }
                ep.add_step(obs, action)
            ep.add_keypose(0, 4, np.r_[0.6, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0], 0.0, [0.6, 0.0, 0.45])
            ep.add_keypose(10, 14, np.r_[0.7, 0.1, 0.6, 0.0, 1.0, 0.0, 0.0], 1.0, [0.7, 0.1, 0.55])


@pytest.mark.slow
def test_homer_train_cli_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="homer_policy")
    store = tmp_path / "store"
    write_tiny_store(store)
    common = ["--data", str(store), "--preset", "cpu", "--batch-size", "2", "--threads", "1", "--no-progress"]
    out = tmp_path / "kp"
    assert (
        homer_main(
            [
                "train",
                "keypose",
                *common,
                "--out",
                str(out),
                "--steps",
                "2",
                "--cond",
                "--num-points",
                "64",
                "--no-prompted-points",
            ]
        )
        == 0
    )  # the hand-made store has no keypoint annotations
    policy = load_policy(out)
    assert isinstance(policy, KeyposePolicy) and policy.config.conditioned and policy.config.drop_rgb_prob == 0.5
    assert not policy.config.cond_point_prompted
    cloud = np.random.default_rng(1).random((64, 6), dtype=np.float32)
    prediction = policy.predict(cloud, np.r_[0.5, 0, 0.8, 1, 0, 0, 0, 0], np.array([0.5, 0.5, 0.5]))
    assert prediction.position.shape == (3,) and 0 <= prediction.next_mode <= 2
    assert homer_main(["train", "keypose", *common, "--out", str(out), "--steps", "3", "--resume"]) == 0
    assert read_config(out)["step"] == 3
    assert f"resuming {out} from step 2" in caplog.text

    out_dense = tmp_path / "dense"
    assert homer_main(["train", "dense", *common, "--out", str(out_dense), "--steps", "2"]) == 0
    dense = load_policy(out_dense)
    assert isinstance(dense, DensePolicy) and dense.config.cameras == ("base1", "base2", "wrist")
    chunk = dense.predict(np.zeros((3, 24, 32, 3), np.uint8), np.r_[0.5, 0, 0.8, 1, 0, 0, 0, 0])
    assert chunk.actions.shape == (16, 7)
    meta = read_config(out_dense)
    assert meta["dataset"] == str(store) and meta["preset"] == "cpu" and meta["num_samples"] == 12
    assert "homer train dense: 12 samples from" in caplog.text
    assert "homer train dense: step 2," in capsys.readouterr().out


def test_homer_train_options_are_the_fields_of_its_typed_config() -> None:
    parser = argparse.ArgumentParser(prog="homer")
    train_cli.register(parser.add_subparsers(dest="command"))
    common = ["--data", "d", "--out", "o"]
    args = parser.parse_args(
        ["train", "keypose", *common, "--cond", "--no-augs", "--episodes", "0-2,5", "--steps", "7", "--no-preload"]
    )
    config = train_cli.config_from_namespace(args)
    run = TrainRunConfig(data=Path("d"), out=Path("o"), episodes=(0, 1, 2, 5), steps=7, preload=False)
    assert config == KeyposeTrainConfig(run=run, cond=True, augmentations=False)
    model, train_cfg = train_cli.build_configs(config)
    assert model == keypose_preset("cpu", conditioned=True, augmentations=False)
    assert train_cfg == dataclasses.replace(train_preset("cpu", "keypose"), steps=7, preload_data=False)
    assert train_cli.build_configs(args) == (model, train_cfg)  # parsed arguments read as their config
    dense = train_cli.config_from_namespace(parser.parse_args(["train", "dense", *common, "--cameras", "wrist"]))
    assert dense == DenseTrainConfig(run=TrainRunConfig(data=Path("d"), out=Path("o")), cameras=("wrist",))
    assert train_cli.build_configs(dense)[0].cameras == ("wrist",)
    for bad in (["--episodes", "3-1"], ["--episodes", "x"], ["--preset", "gpu"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["train", "dense", *common, *bad])
