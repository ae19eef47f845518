"""``homer fit``: a keypose policy's decisions against a dataset's keypose labels."""

from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from homer.clients.sim.collect import CollectConfig, collect
from homer_client.vocabulary import PolicyMode

from homer.cli import main
from homer_policy.data.readers import KeyposeSamples
from homer_policy.tiny import save_dense, save_keypose


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "cube"
    assert collect(CollectConfig(task="cube", out=out, episodes=2, seed_start=0, image_size=32)) == 0
    return out


def test_fit_reports_each_keypose_index_against_its_labels(demos, tmp_path, capsys) -> None:
    keypose = save_keypose(tmp_path / "keypose")  # the tiny policy: gripper closed, dense next, always
    assert main(["fit", str(keypose), "--data", str(demos)]) == 0
    report = json.loads(capsys.readouterr().out)
    samples = KeyposeSamples(demos, temporal_augmentation=0.0)
    labels = [samples[i] for i in range(len(samples))]
    assert report["episodes"] == 2 and report["all"]["segments"] == len(labels)
    by_index: dict[str, list[dict]] = {}
    for i, label in enumerate(labels):
        by_index.setdefault(str(samples.keypose_row(i)), []).append(label)
    assert set(report["by_keypose"]) == set(by_index)
    for index, rows in by_index.items():
        group = report["by_keypose"][index]
        assert group["segments"] == len(rows)
        closed = np.mean([float(r["target_gripper"]) > 0.5 for r in rows])
        dense_next = np.mean([int(r["next_mode"]) == PolicyMode.DENSE.label for r in rows])
        assert group["gripper_agrees"] == pytest.approx(closed, abs=1e-3)
        assert group["next_mode_agrees"] == pytest.approx(dense_next, abs=1e-3)
        errors = group["position_error_m"]
        assert 0.0 <= errors["median"] <= errors["max"] and np.isfinite(errors["max"])
        assert 0.0 <= group["rotation_error_deg"]["max"] <= 180.0


def test_fit_refuses_a_dense_checkpoint_by_name(demos, tmp_path, capsys) -> None:
    dense = save_dense(tmp_path / "dense")
    assert main(["fit", str(dense), "--data", str(demos)]) == 2
    assert "dense checkpoint, not a keypose one" in capsys.readouterr().err
