"""``homer keypoints annotate`` on real collected demonstrations: the colour backend's points at the
keypose steps, in-process and through a real keypoint server; atomic writes; HoMeR-Cond training
conditions on those points."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
from homer.clients.keypoints.annotate import annotate_dataset, keypose_steps
from homer.services.keypoints.server import SERVICE_NAME, KeypointServicer, add_to_server
from homer.services.server import build_server

from homer.cli import main
from homer_keypoints.backends import BackendOptions, BackendRegistry
from homer_policy.config import keypose_preset
from homer_policy.data.readers import PROMPTED_POINT_KEY, KeyposeSamples
from homer_policy.data.store import DatasetError, open_dataset, write_annotation
from homer_policy.keypose.training import KeyposeTraining

CUBE_HALF_EXTENT_M = 0.02


def exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """Two real cube demonstrations (64 px images), never annotated."""
    path = tmp_path_factory.mktemp("annotate") / "cube"
    assert exit_code(["collect", "--task", "cube", "--episodes", "2", "--out", str(path), "--image-size", "64"]) == 0
    return path


@pytest.fixture
def data(demos, tmp_path) -> Path:
    copy = tmp_path / "cube"
    shutil.copytree(demos, copy)
    return copy


def test_colour_points_land_on_the_cube_at_every_keypose_step(data, capsys) -> None:
    assert exit_code(["keypoints", "annotate", "--data", str(data), "--no-progress"]) == 0
    assert '"located":' in capsys.readouterr().out
    for episode in open_dataset(data):
        points = np.asarray(episode[PROMPTED_POINT_KEY][:])
        assert points.shape == (episode.num_steps, 3)
        steps = keypose_steps(episode)
        salient = episode.keyposes()["salient_point_world"]
        in_segment = np.zeros(episode.num_steps, bool)
        for step, k in steps:
            in_segment[step] = True
            if np.isnan(points[step]).any():
                continue  # the arm may hide the cube late in a reach
            # on the cube's visible surface: within its half-diagonal of the annotated centre, and
            # above it (the cameras look down on the top face)
            distance_m = float(np.linalg.norm(points[step] - salient[k]))
            assert distance_m <= np.sqrt(3) * CUBE_HALF_EXTENT_M + 0.005, (step, points[step], salient[k])
            assert points[step, 2] > salient[k, 2]
        assert np.isnan(points[~in_segment]).all()  # no point where no keypose is learned
        located = int(np.isfinite(points[in_segment]).all(axis=1).sum())
        assert located >= 0.8 * len(steps)
        group_attrs = episode.group_attrs("keypoints")
        assert group_attrs["prompt"] == "green cube" and group_attrs["backend"] == "color"
        assert group_attrs["annotated"] == len(steps) and group_attrs["located"] == located
    # the training samples carry the point of their own step
    samples = KeyposeSamples(data)
    assert samples.prompted_fraction() >= 0.8
    episode = open_dataset(data).episode(0)
    np.testing.assert_allclose(samples[0]["prompted_point"], episode[PROMPTED_POINT_KEY][0], rtol=0, atol=1e-6)


def test_annotating_again_needs_overwrite_and_keeps_the_points(data, capsys) -> None:
    assert exit_code(["keypoints", "annotate", "--data", str(data), "--no-progress"]) == 0
    before = np.asarray(open_dataset(data).episode(0)[PROMPTED_POINT_KEY][:])
    assert exit_code(["keypoints", "annotate", "--data", str(data), "--no-progress"]) == 2
    assert "already have prompted points" in capsys.readouterr().err
    np.testing.assert_array_equal(open_dataset(data).episode(0)[PROMPTED_POINT_KEY][:], before)
    # a prompt naming another colour finds nothing near the annotation: every point is missing
    assert (
        exit_code(
            ["keypoints", "annotate", "--data", str(data), "--prompt", "red cube", "--overwrite", "--no-progress"]
        )
        == 0
    )
    assert np.isnan(open_dataset(data).episode(0)[PROMPTED_POINT_KEY][:]).all()
    assert not [p for p in (data / "episodes").iterdir() if p.name.startswith(".")]  # nothing left over


def test_a_keypoint_server_gives_the_in_process_points(data, tmp_path) -> None:
    local = tmp_path / "local"
    shutil.copytree(data, local)
    assert exit_code(["keypoints", "annotate", "--data", str(local), "--no-progress"]) == 0
    servicer = KeypointServicer(BackendRegistry(["color"], BackendOptions()), "color")
    running = build_server([add_to_server(servicer)], [SERVICE_NAME], port=0, token="annotate-token")
    try:
        # a server that wants a token: refused without it (nothing written), served with it
        assert (
            exit_code(["keypoints", "annotate", "--data", str(data), "--server", running.address, "--no-progress"]) == 2
        )
        assert all(ep.get(PROMPTED_POINT_KEY) is None for ep in open_dataset(data))
        assert (
            exit_code(
                [
                    "keypoints",
                    "annotate",
                    "--data",
                    str(data),
                    "--server",
                    running.address,
                    "--token",
                    "annotate-token",
                    "--no-progress",
                ]
            )
            == 0
        )
    finally:
        running.stop(grace=None)
    for a, b in zip(open_dataset(local), open_dataset(data)):
        # PNG is lossless and depth travels as float32: the same pixels, the same points
        np.testing.assert_allclose(a[PROMPTED_POINT_KEY][:], b[PROMPTED_POINT_KEY][:], rtol=0, atol=1e-9)
    attrs = open_dataset(data).episode(0).group_attrs("keypoints")
    assert attrs["backend"] == "color" and attrs["server"] == running.address


def test_points_far_from_the_annotation_and_misses_are_stored_as_missing(data) -> None:
    calls = []

    def locate(prompt: str, obs: dict):
        calls.append(prompt)
        return None if len(calls) % 3 == 0 else np.array([9.0, 9.0, 9.0]) if len(calls) % 3 == 1 else np.zeros(3) + 0.5

    results = annotate_dataset(str(data), locate, "test", prompt="thing", max_distance_m=100.0, progress=False)
    assert set(calls) == {"thing"}
    assert sum(r.annotated for r in results) == len(calls)
    assert sum(r.located for r in results) == len(calls) - len(calls) // 3
    results = annotate_dataset(str(data), locate, "test", max_distance_m=0.5, overwrite=True, progress=False)
    assert sum(r.too_far for r in results) > 0
    points = np.concatenate([np.asarray(ep[PROMPTED_POINT_KEY][:]) for ep in open_dataset(data)])
    assert not np.any(np.all(points == 9.0, axis=1))  # the far points were not stored


def test_write_annotation_is_all_or_nothing(data) -> None:
    name = open_dataset(data).episodes[0]
    with pytest.raises(DatasetError, match="lower-case name other than"):
        write_annotation(data, name, "keyposes", {"x": np.zeros(3)})
    with pytest.raises(DatasetError, match="no complete episode"):
        write_annotation(data, "ep_999999", "keypoints", {"x": np.zeros(3)})

    class Boom:
        def __array__(self, *args, **kwargs):
            raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_annotation(data, name, "keypoints", {"a": np.zeros(3), "b": Boom()})
    assert open_dataset(data).episode(0).get("keypoints/a") is None
    assert not [p for p in (data / "episodes").iterdir() if p.name.startswith(".")]
    write_annotation(data, name, "keypoints", {"a": np.arange(3.0)}, {"note": "x"})
    np.testing.assert_array_equal(open_dataset(data).episode(0)["keypoints/a"][:], np.arange(3.0))


def test_cond_training_conditions_on_the_prompted_point(data, capsys) -> None:
    # unannotated: the cpu HoMeR-Cond preset says what to run first
    assert (
        exit_code(
            [
                "train",
                "keypose",
                "--cond",
                "--data",
                str(data),
                "--out",
                str(data.parent / "run"),
                "--steps",
                "1",
                "--no-progress",
            ]
        )
        == 2
    )
    assert "homer keypoints annotate --data" in capsys.readouterr().err
    assert exit_code(["keypoints", "annotate", "--data", str(data), "--no-progress"]) == 0
    samples = KeyposeSamples(data)
    data_list = [s for s in (samples[i] for i in range(len(samples))) if np.isfinite(s["prompted_point"]).all()][:4]
    assert len(data_list) == 4
    cfg = dataclasses.replace(
        keypose_preset("cpu", conditioned=True),
        num_points=64,
        top_k=4,
        cond_given_prob=1.0,
        cond_point_noise_m=0.0,
        drop_rgb_prob=0.0,
        distractor_prob=0.0,
    )
    assert cfg.cond_point_prompted
    task = KeyposeTraining.from_dataset(cfg, samples)
    batch = task.collate(data_list, np.random.default_rng(0), train=True)
    shifted_salient = task.normalizer.denormalize(batch.salient_point.numpy())
    for i, sample in enumerate(data_list):
        shift = shifted_salient[i] - sample["salient_point"]  # the sample's translation augmentation
        given = task.normalizer.denormalize(batch.offset_point[i].numpy())
        np.testing.assert_allclose(given, sample["prompted_point"] + shift, atol=1e-5)
    # without a prompted point the sample falls back to a surface point near the annotation
    missing = [{**s, "prompted_point": np.full(3, np.nan, np.float32)} for s in data_list]
    fallback = task.collate(missing, np.random.default_rng(0), train=True)
    assert torch.isfinite(fallback.offset_point).all()
    distance_m = torch.linalg.norm(fallback.offset_point - fallback.salient_point, dim=-1) * task.normalizer.scale_m
    assert float(distance_m.max()) <= cfg.cond_point_surface_m + 1e-5
    assert not torch.allclose(fallback.offset_point, batch.offset_point)


def test_a_failed_replacement_keeps_the_old_group_and_stale_folders_are_swept(data, monkeypatch) -> None:
    import homer_policy.data.store as store

    name = open_dataset(data).episodes[0]
    write_annotation(data, name, "keypoints", {"a": np.arange(3.0)})
    stale = data / "episodes" / ".incomplete-killedannotator"  # what a killed annotator leaves
    stale.mkdir()
    real_rename = os.rename

    failed = []

    def rename(src, dst):
        if Path(dst).name == "keypoints" and not failed:  # the new group's move into the episode fails ...
            failed.append(src)
            raise OSError("disk gone")
        real_rename(src, dst)

    monkeypatch.setattr(store.os, "rename", rename)
    with pytest.raises(OSError, match="disk gone"):
        write_annotation(data, name, "keypoints", {"a": np.zeros(3)}, overwrite=True)
    monkeypatch.setattr(store.os, "rename", real_rename)
    # ... and the old group is back in place, whole; nothing is left over
    np.testing.assert_array_equal(open_dataset(data).episode(0)["keypoints/a"][:], np.arange(3.0))
    assert not [p for p in (data / "episodes").iterdir() if p.name.startswith(".")]


def test_steps_without_depth_or_with_non_finite_points_are_missing(data) -> None:
    calls = []

    def locate(prompt: str, obs: dict):
        calls.append(prompt)
        if len(calls) % 2:
            raise LookupError("no valid depth within 7x7 px")  # what backproject raises
        return np.array([np.nan, 0.0, 0.0])

    results = annotate_dataset(str(data), locate, "test", progress=False)
    assert sum(r.annotated for r in results) == len(calls) > 0
    assert sum(r.located for r in results) == 0
    assert all(np.isnan(np.asarray(ep[PROMPTED_POINT_KEY][:])).all() for ep in open_dataset(data))
