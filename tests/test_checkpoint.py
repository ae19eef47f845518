"""Checkpoints: safetensors + JSON round trips give the same predictions; pickles are refused."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from homer_policy.checkpoint import (
    CONFIG_FILE,
    MODEL_FILE,
    CheckpointError,
    check_safetensors_file,
    load_policy,
    read_config,
    save_checkpoint,
)
from homer_policy.config import DenseConfig, KeyposeConfig, config_to_json
from homer_policy.dense.policy import DensePolicy
from homer_policy.dense.synthetic import dense_samples
from homer_policy.dense.training import DenseTraining
from homer_policy.keypose.policy import KeyposePolicy
from homer_policy.keypose.synthetic import keypose_samples
from homer_policy.keypose.training import KeyposeTraining

torch.set_num_threads(1)

KEYPOSE = KeyposeConfig(num_points=64, hidden_dim=32, num_layers=1, num_heads=2, top_k=4, conditioned=True)
DENSE = DenseConfig(
    cameras=("wrist",), resize_hw=(32, 32), crop_hw=(28, 28), resnet_width=8, resnet_stem_pool=False,
    spatial_softmax_keypoints=4, image_feature_dim=8, unet_down_dims=(16, 32), step_embed_dim=8, mode_head_hidden=16,
    num_inference_steps=3,
)  # fmt: skip


def _save(task: KeyposeTraining | DenseTraining, model: torch.nn.Module, directory: Path) -> None:
    meta = {
        "policy": task.kind,
        "preset": "test",
        "model_config": config_to_json(task.config),
        "train_config": {},
        "normalization": task.normalization_json(),
        "dataset": "",
        "step": 0,
        "metrics": {},
    }
    save_checkpoint(directory, model.state_dict(), meta)


def test_keypose_round_trip_same_predictions(tmp_path: Path) -> None:
    data = keypose_samples(3, seed=0, num_points=200)
    task = KeyposeTraining.from_dataset(KEYPOSE, data)
    torch.manual_seed(0)
    model = task.build_model()
    original = KeyposePolicy(model, task.normalizer)
    _save(task, model, tmp_path / "kp")
    loaded = load_policy(tmp_path / "kp")
    assert isinstance(loaded, KeyposePolicy) and loaded.config == KEYPOSE and loaded.preset == "test"
    for salient in (None, data[0]["salient_point"]):
        a = original.predict(data[0]["point_cloud"], data[0]["proprio"], salient)
        b = loaded.predict(data[0]["point_cloud"], data[0]["proprio"], salient)
        assert np.array_equal(a.position, b.position) and np.array_equal(a.saliency, b.saliency)
        assert np.array_equal(a.quaternion, b.quaternion) and a.next_mode == b.next_mode
    config = read_config(tmp_path / "kp")
    assert config["format"] == "homer-policy-checkpoint" and config["format_version"] == 1


def test_dense_round_trip_same_predictions(tmp_path: Path) -> None:
    data = dense_samples(4, num_cameras=1, image_hw=(32, 32))
    task = DenseTraining.from_dataset(DENSE, data)
    model = task.build_model()
    _save(task, model, tmp_path / "dense")
    original = DensePolicy(model, task.actions, task.proprio, seed=3)
    loaded = load_policy(tmp_path / "dense")
    assert isinstance(loaded, DensePolicy)
    loaded.generator.manual_seed(3)
    a = original.predict(data[0]["images"], data[0]["proprio"])
    b = loaded.predict(data[0]["images"], data[0]["proprio"])
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.modes, b.modes)


def _valid_checkpoint(tmp_path: Path) -> Path:
    data = keypose_samples(2, seed=1, num_points=100)
    task = KeyposeTraining.from_dataset(KEYPOSE, data)
    _save(task, task.build_model(), tmp_path / "ok")
    return tmp_path / "ok"


def test_pickled_weights_are_refused(tmp_path: Path) -> None:
    directory = _valid_checkpoint(tmp_path)
    state = torch.nn.Linear(2, 2).state_dict()
    torch.save(state, directory / MODEL_FILE)  # a zip of pickles, under the safetensors name
    with pytest.raises(CheckpointError, match="zip archive"):
        load_policy(directory)
    with (directory / MODEL_FILE).open("wb") as f:
        pickle.dump({"weight": np.zeros(3)}, f)
    with pytest.raises(CheckpointError, match="pickle"):
        load_policy(directory)
    (directory / MODEL_FILE).write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    with pytest.raises(CheckpointError, match="not a safetensors"):
        check_safetensors_file(directory / MODEL_FILE)


def test_pickle_files_and_foreign_directories_are_refused(tmp_path: Path) -> None:
    pt = tmp_path / "policy.pt"
    torch.save({"a": torch.zeros(1)}, pt)
    with pytest.raises(CheckpointError, match="pickled PyTorch checkpoint"):
        load_policy(pt)
    with pytest.raises(CheckpointError, match="config.json is missing"):
        load_policy(tmp_path)
    directory = _valid_checkpoint(tmp_path)
    config = json.loads((directory / CONFIG_FILE).read_text())
    (directory / CONFIG_FILE).write_text(json.dumps({**config, "format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a homer policy checkpoint"):
        load_policy(directory)
    (directory / CONFIG_FILE).write_text(json.dumps({**config, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format_version 99"):
        load_policy(directory)


def test_weights_that_do_not_match_the_config_are_refused(tmp_path: Path) -> None:
    directory = _valid_checkpoint(tmp_path)
    config = json.loads((directory / CONFIG_FILE).read_text())
    config["model_config"]["num_layers"] = 2
    (directory / CONFIG_FILE).write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="do not match"):
        load_policy(directory)
