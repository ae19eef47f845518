"""The dataset store, the training readers, ``homer replay`` and ``homer info`` on synthetic data."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import zarr
from homer_client.geometry import quat_conjugate, quat_multiply, quat_to_rotvec, yaw_to_quat
from homer_client.vocabulary import POLICY_MODE_NAMES, PolicyMode
from zarr.storage import LocalStore

from homer_policy.data.readers import DENSE, KEYPOSE, TERMINATE, DenseSamples, KeyposeSamples
from homer_policy.data.store import (
    FORMAT_VERSION,
    INCOMPLETE_PREFIX,
    DatasetError,
    DatasetWriter,
    FormatVersionError,
    open_dataset,
)

CAMERAS = ("base1", "base2", "wrist")
H, W, N = 16, 20, 32
REPO = Path(__file__).resolve().parents[1]


def random_step(
    rng: np.random.Generator, t: int, mode: str = "dense", segment: int = 0, fx: float = 50.0
) -> tuple[dict, dict]:
    """A random but well-formed (obs, action) pair."""
    intrinsics = np.array([[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1]])
    obs = {
        "rgb": {c: rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for c in CAMERAS},
        "depth": {c: rng.uniform(0.1, 3.0, (H, W)).astype(np.float32) for c in CAMERAS},
        "intrinsics": {c: intrinsics for c in CAMERAS},
        "world_from_camera": {c: np.vstack([rng.normal(size=(3, 4)), [0, 0, 0, 1]]) for c in CAMERAS},
        "point_cloud": rng.random((N, 6), dtype=np.float32),
        "ee_pose_world": np.r_[rng.normal(size=3), yaw_to_quat(rng.uniform(-3, 3))],
        "ee_pose_base": np.r_[rng.normal(size=3), yaw_to_quat(rng.uniform(-3, 3))],
        "gripper_opening": float(rng.random()),
        "base_pose": rng.normal(size=3),
        "q": rng.normal(size=10),
        "segmentation": {c: np.zeros((H, W), np.int32) for c in CAMERAS},  # ignored by the writer
    }
    action = {
        "ee_target_world": np.r_[rng.normal(size=3), yaw_to_quat(rng.uniform(-3, 3))],
        "gripper": float(rng.random()),
        "mode": mode,
        "segment": segment,
    }
    return obs, action


def episode_dirs(path: Path) -> list[str]:
    """Names of the directories under ``episodes/`` (complete, incomplete or stray)."""
    return sorted(p.name for p in (path / "episodes").iterdir() if p.is_dir())


def make_writer(path: Path, **kwargs) -> DatasetWriter:
    return DatasetWriter(path, cameras=CAMERAS, image_size=(H, W), control_hz=10.0, num_points=N, **kwargs)


def write_random_dataset(path: Path, seed: int = 0) -> list[list[tuple[dict, dict]]]:
    """Two episodes (the second with changing intrinsics); returns the steps written."""
    rng = np.random.default_rng(seed)
    writer = make_writer(path, metadata={"sim": "synthetic"})
    recorded = []
    for e, (task, T) in enumerate((("cube", 7), ("drawer", 5))):
        steps = [
            random_step(rng, t, mode=POLICY_MODE_NAMES[t % 3], segment=t // 2, fx=50.0 + (t if e == 1 else 0))
            for t in range(T)
        ]
        with writer.episode(task=task, seed=e, attrs={"target_object": f"obj{e}", "tags": ["a", "b"]}) as ep:
            for obs, action in steps:
                ep.add_step(obs, action)
            ep.add_keypose(0, 2, np.r_[1, 2, 3, yaw_to_quat(0.3)], 1.0, [0.5, 0.5, 0.5])
            ep.add_keypose(3, T, np.r_[4, 5, 6, yaw_to_quat(-0.3)], 0.0, [0.1, 0.2, 0.3])
            ep.set_success(e == 0)
        recorded.append(steps)
    return recorded


def test_round_trip_every_array(tmp_path: Path) -> None:
    path = tmp_path / "data"
    recorded = write_random_dataset(path)
    dataset = open_dataset(path)
    assert len(dataset) == 2 and dataset.episodes == ["ep_000000", "ep_000001"]
    assert dataset.meta.format_version == FORMAT_VERSION
    assert dataset.meta.cameras == CAMERAS and dataset.meta.image_size == (H, W)
    assert dataset.meta.control_hz == 10.0 and dataset.meta.num_points == N
    assert dataset.meta.metadata == {"sim": "synthetic"}
    for e, steps in enumerate(recorded):
        ep = dataset.episode(e)
        T = len(steps)
        assert ep.num_steps == T and ep["rgb/base1"].shape == (T, H, W, 3)
        assert ep.task == ("cube", "drawer")[e] and ep.seed == e and ep.success == (e == 0)
        assert (
            ep.attrs["target_object"] == f"obj{e}" and ep.attrs["tags"] == ["a", "b"] and ep.attrs["num_keyposes"] == 2
        )
        for cam in CAMERAS:
            np.testing.assert_array_equal(ep[f"rgb/{cam}"][:], np.stack([o["rgb"][cam] for o, _ in steps]))
            assert ep[f"rgb/{cam}"].dtype == np.uint8 and ep[f"rgb/{cam}"].chunks == (1, H, W, 3)
            np.testing.assert_array_equal(ep[f"depth/{cam}"][:], np.stack([o["depth"][cam] for o, _ in steps]))
            assert ep[f"depth/{cam}"].dtype == np.float32 and ep[f"depth/{cam}"].chunks == (1, H, W)
            np.testing.assert_array_equal(
                ep[f"world_from_camera/{cam}"][:], np.stack([o["world_from_camera"][cam] for o, _ in steps])
            )
            for t, (o, _) in enumerate(steps):
                np.testing.assert_array_equal(ep.intrinsics(cam, t), o["intrinsics"][cam])
        assert ep["intrinsics/wrist"].shape == ((3, 3) if e == 0 else (T, 3, 3))
        np.testing.assert_array_equal(ep["point_cloud"][:], np.stack([o["point_cloud"] for o, _ in steps]))
        for key in ("ee_pose_world", "ee_pose_base", "gripper_opening", "base_pose", "q"):
            np.testing.assert_array_equal(ep[key][:], np.stack([np.asarray(o[key]) for o, _ in steps]))
        np.testing.assert_array_equal(
            ep["action/ee_target_world"][:], np.stack([a["ee_target_world"] for _, a in steps])
        )
        np.testing.assert_array_equal(ep["action/gripper"][:], [a["gripper"] for _, a in steps])
        np.testing.assert_array_equal(ep["action/mode"][:], [PolicyMode(a["mode"]).label for _, a in steps])
        assert ep["action/mode"].dtype == np.int8
        np.testing.assert_array_equal(ep["action/segment"][:], [a["segment"] for _, a in steps])
        kp = ep.keyposes()
        np.testing.assert_array_equal(kp["start_step"], [0, 3])
        np.testing.assert_array_equal(kp["end_step"], [2, T])
        np.testing.assert_array_equal(
            kp["target_pose_world"], [np.r_[1, 2, 3, yaw_to_quat(0.3)], np.r_[4, 5, 6, yaw_to_quat(-0.3)]]
        )
        np.testing.assert_array_equal(kp["gripper"], [1.0, 0.0])
        np.testing.assert_array_equal(kp["salient_point_world"], [[0.5, 0.5, 0.5], [0.1, 0.2, 0.3]])
        assert "segmentation/base1" not in ep.keys()


def test_reopen_appends_and_refuses_mismatch(tmp_path: Path) -> None:
    path = tmp_path / "data"
    write_random_dataset(path)
    rng = np.random.default_rng(1)
    writer = make_writer(path, metadata={"sim": "synthetic", "extra": 2})
    with writer.episode(task="cube", seed=9) as ep:
        ep.add_step(*random_step(rng, 0))
    dataset = open_dataset(path)
    assert dataset.episodes[-1] == "ep_000002" and dataset.episode(-1).success is None
    assert dataset.meta.metadata == {"sim": "synthetic", "extra": 2}
    with pytest.raises(DatasetError, match="cameras"):
        DatasetWriter(path, cameras=("base1", "wrist"), image_size=(H, W), num_points=N)
    with pytest.raises(DatasetError, match="image_size"):
        DatasetWriter(path, cameras=CAMERAS, image_size=(H + 1, W), num_points=N)
    with pytest.raises(DatasetError, match="num_points"):
        DatasetWriter(path, cameras=CAMERAS, image_size=(H, W), num_points=N + 1)
    with pytest.raises(DatasetError, match="metadata"):
        make_writer(path, metadata={"sim": "other"})


def test_bad_steps_are_refused_with_clear_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    writer = make_writer(tmp_path / "data")
    with pytest.raises(DatasetError, match=r"rgb.*'wrist'.*uint8"):
        with writer.episode(task="cube", seed=0) as ep:
            obs, action = random_step(rng, 0)
            obs["rgb"]["wrist"] = obs["rgb"]["wrist"][:-1]
            ep.add_step(obs, action)
    with pytest.raises(DatasetError, match="mode"):
        with writer.episode(task="cube", seed=0) as ep:
            obs, action = random_step(rng, 0)
            ep.add_step(obs, {**action, "mode": "sprint"})
    with pytest.raises(DatasetError, match="missing 'point_cloud'"):
        with writer.episode(task="cube", seed=0) as ep:
            obs, action = random_step(rng, 0)
            del obs["point_cloud"]
            ep.add_step(obs, action)
    with pytest.raises(DatasetError, match="ends after"):
        with writer.episode(task="cube", seed=0) as ep:
            ep.add_step(*random_step(rng, 0))
            ep.add_keypose(0, 5, np.r_[0, 0, 0, 1, 0, 0, 0], 0.0, [0, 0, 0])
    with pytest.raises(DatasetError, match="at least one step"):
        with writer.episode(task="cube", seed=0):
            pass
    with pytest.raises(DatasetError, match="reserved"):
        with writer.episode(task="cube", seed=0, attrs={"num_steps": 3}):
            pass
    assert len(open_dataset(tmp_path / "data")) == 0
    assert episode_dirs(tmp_path / "data") == []


def test_exception_inside_episode_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "data"
    rng = np.random.default_rng(3)
    writer = make_writer(path, flush_every=2)
    with pytest.raises(RuntimeError, match="expert failed"):
        with writer.episode(task="cube", seed=0) as ep:
            for t in range(5):
                ep.add_step(*random_step(rng, t))  # 4 steps reach disk before the failure
            raise RuntimeError("expert failed")
    assert len(open_dataset(path)) == 0
    assert episode_dirs(path) == []
    with writer.episode(task="cube", seed=1) as ep:  # the writer is still usable
        ep.add_step(*random_step(rng, 0))
    assert open_dataset(path).episodes == ["ep_000000"]


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_dataset import make_writer, random_step
    rng = np.random.default_rng(0)
    writer = make_writer({path!r}, flush_every=2)
    with writer.episode(task="cube", seed=0) as ep:
        for t in range(3):
            ep.add_step(*random_step(rng, t))
    with writer.episode(task="cube", seed=1) as ep:
        for t in range(5):
            ep.add_step(*random_step(rng, t))
        print("READY", flush=True)
        time.sleep(60)
    """
)


def test_sigkilled_writer_leaves_no_complete_looking_episode(tmp_path: Path) -> None:
    path = tmp_path / "data"
    script = KILLED_WRITER.format(tests=str(REPO / "tests"), path=str(path))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "READY"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    leftovers = [p for p in (path / "episodes").iterdir() if p.name.startswith(INCOMPLETE_PREFIX)]
    assert len(leftovers) == 1 and (leftovers[0] / "rgb" / "base1").is_dir()  # partial data reached disk
    dataset = open_dataset(path)
    assert dataset.episodes == ["ep_000000"]
    assert dataset.episode(0).num_steps == 3 and dataset.episode(0)["rgb/wrist"][:].shape == (3, H, W, 3)

    writer = make_writer(path)  # cleans up the dead writer's directory, then appends
    assert not any(p.name.startswith(INCOMPLETE_PREFIX) for p in (path / "episodes").iterdir())
    rng = np.random.default_rng(4)
    with writer.episode(task="cube", seed=2) as ep:
        ep.add_step(*random_step(rng, 0))
    assert open_dataset(path).episodes == ["ep_000000", "ep_000001"]
    assert episode_dirs(path) == ["ep_000000", "ep_000001"]


KILLED_LOOP = textwrap.dedent(
    """
    import sys
    import numpy as np
    sys.path.insert(0, {tests!r})
    from test_dataset import make_writer, random_step
    rng = np.random.default_rng()
    writer = make_writer({path!r}, flush_every=1)
    for n in range(10**6):
        with writer.episode(task="cube", seed=0) as ep:
            for t in range(3):
                ep.add_step(*random_step(rng, t))
            ep.add_keypose(0, 3, np.r_[0, 0, 0, 1, 0, 0, 0], 1.0, [0, 0, 0])
        if n == 0:
            print("STARTED", flush=True)  # one episode is committed
    """
)


def test_writer_killed_at_random_moments_keeps_the_dataset_consistent(tmp_path: Path) -> None:
    """SIGKILL an endlessly committing writer at arbitrary points (mid-step, mid-commit, mid-listing)."""
    path = tmp_path / "data"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    delays = np.random.default_rng(7).uniform(0.05, 0.6, size=3)
    for delay in delays:
        script = KILLED_LOOP.format(tests=str(REPO / "tests"), path=str(path))
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "STARTED"
            try:
                proc.wait(timeout=float(delay))
            except subprocess.TimeoutExpired:
                pass
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        assert proc.returncode == -signal.SIGKILL
        dataset = open_dataset(path)
        for ep in dataset:
            assert ep.num_steps == 3 and ep.attrs["num_keyposes"] == 1
            for key in ep.keys():
                data = ep[key][:]
                assert key.startswith(("intrinsics/", "keyposes/")) or data.shape[0] == 3, key
        make_writer(path)  # clean-up: only listed episodes remain
        assert episode_dirs(path) == dataset.episodes
    assert len(open_dataset(path)) >= len(delays)


def test_unlisted_episode_is_ignored_and_cleaned(tmp_path: Path) -> None:
    """A crash between the rename and the listing leaves an unlisted ep_* directory."""
    path = tmp_path / "data"
    write_random_dataset(path)
    import shutil

    shutil.copytree(path / "episodes" / "ep_000001", path / "episodes" / "ep_000002")
    assert open_dataset(path).episodes == ["ep_000000", "ep_000001"]
    make_writer(path)
    assert not (path / "episodes" / "ep_000002").exists()


def test_live_writers_share_a_dataset(tmp_path: Path) -> None:
    path = tmp_path / "data"
    rng = np.random.default_rng(5)
    first = make_writer(path, flush_every=1)
    with first.episode(task="cube", seed=0) as ep_a:
        ep_a.add_step(*random_step(rng, 0))
        second = make_writer(path)  # its clean-up must not delete the episode in progress
        with second.episode(task="cube", seed=1) as ep_b:
            ep_b.add_step(*random_step(rng, 0))
        ep_a.add_step(*random_step(rng, 1))
    dataset = open_dataset(path)
    assert dataset.episodes == ["ep_000000", "ep_000001"]
    assert [dataset.episode(i).seed for i in range(2)] == [1, 0]
    assert dataset.episode(1).num_steps == 2


def test_format_version_and_foreign_paths_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "data"
    write_random_dataset(path)
    root = zarr.open_group(LocalStore(path), mode="r+")
    root.attrs["format_version"] = FORMAT_VERSION + 1
    message = rf"format_version {FORMAT_VERSION + 1}.*format_version {FORMAT_VERSION}"
    with pytest.raises(FormatVersionError, match=message):
        open_dataset(path)
    with pytest.raises(FormatVersionError, match=message):
        make_writer(path)
    root.attrs["format_version"] = 0
    with pytest.raises(FormatVersionError, match=rf"format_version 0.*format_version {FORMAT_VERSION}"):
        open_dataset(path)

    with pytest.raises(FileNotFoundError, match="no dataset"):
        open_dataset(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hello")
    with pytest.raises(DatasetError, match="not a HoMeR dataset"):
        open_dataset(tmp_path / "plain")
    with pytest.raises(DatasetError, match="not a HoMeR dataset"):
        make_writer(tmp_path / "plain")
    zarr.create_group(LocalStore(tmp_path / "other"), attributes={"hello": 1})
    with pytest.raises(DatasetError, match="not a HoMeR dataset"):
        open_dataset(tmp_path / "other")


# --------------------------------------------------------------------------- readers on a hand-built episode

T_HAND = 12
MODES_HAND = ["keypose"] * 5 + ["dense"] * 5 + ["keypose", "terminate"]
SEGMENTS_HAND = [0] * 5 + [1] * 5 + [2, 3]


def target_pose(s: int) -> np.ndarray:
    """Commanded target of step s: +0.1 m in x and +0.05 rad of yaw per step."""
    return np.r_[0.1 * s, 0.0, 1.0, yaw_to_quat(0.05 * s)]


def measured_pose(s: int) -> np.ndarray:
    return np.r_[0.1 * s - 0.01, 0.02, 1.0, yaw_to_quat(0.05 * s - 0.1)]


def write_hand_built(path: Path, segments: list[int] = SEGMENTS_HAND) -> None:
    rng = np.random.default_rng(6)
    writer = make_writer(path)
    with writer.episode(task="cube", seed=0) as ep:
        for t in range(T_HAND):
            obs, action = random_step(rng, t, mode=MODES_HAND[t], segment=segments[t])
            obs["ee_pose_world"] = measured_pose(t)
            obs["gripper_opening"] = 0.01 * t
            action["ee_target_world"] = target_pose(t)
            action["gripper"] = 0.05 * t
            ep.add_step(obs, action)
        # The first target has w < 0: the reader must flip it to w >= 0.
        ep.add_keypose(0, 5, np.r_[0.3, 0.2, 0.1, -yaw_to_quat(0.4)], 1.0, [0.3, 0.2, 0.0])
        ep.add_keypose(10, 11, np.r_[0.0, 0.0, 0.5, yaw_to_quat(0.1)], 0.0, [0.0, 0.1, 0.0])


def test_keypose_samples_labels_and_augmentation(tmp_path: Path) -> None:
    path = tmp_path / "hand"
    write_hand_built(path)
    ks = KeyposeSamples(path, temporal_augmentation=0.2)
    assert len(ks) == 3  # segment of 5 steps: start + floor(0.2 * 5) = 2; segment of 1 step: 1
    assert len(KeyposeSamples(path, temporal_augmentation=0.0)) == 2
    assert len(KeyposeSamples(path, temporal_augmentation=0.5)) == 4  # 1 + floor(2.5), + 1
    assert len(KeyposeSamples(path, temporal_augmentation=1.0)) == 6  # the whole segment, + 1

    dataset = open_dataset(path)
    first, augmented, last = ks[0], ks[1], ks[2]
    for sample in (first, augmented, last):
        assert sample["point_cloud"].shape == (N, 6) and sample["point_cloud"].dtype == np.float32
        assert sample["proprio"].shape == (8,) and sample["proprio"].dtype == np.float32
        assert sample["salient_point"].shape == (3,) and sample["salient_point"].dtype == np.float32
        assert sample["target_position"].shape == (3,) and sample["target_position"].dtype == np.float32
        assert sample["target_quaternion"].shape == (4,) and sample["target_quaternion"].dtype == np.float32
        assert sample["target_gripper"].shape == () and sample["target_gripper"].dtype == np.float32
        assert sample["next_mode"].shape == () and sample["next_mode"].dtype == np.int64
    np.testing.assert_array_equal(first["point_cloud"], dataset.episode(0)["point_cloud"][0])
    np.testing.assert_array_equal(augmented["point_cloud"], dataset.episode(0)["point_cloud"][1])
    np.testing.assert_allclose(augmented["proprio"], np.r_[measured_pose(1), 0.01], atol=1e-7)
    for sample in (first, augmented):
        np.testing.assert_allclose(sample["target_position"], [0.3, 0.2, 0.1], atol=1e-7)
        np.testing.assert_allclose(sample["target_quaternion"], yaw_to_quat(0.4), atol=1e-7)
        assert sample["target_gripper"] == 1.0 and int(sample["next_mode"]) == DENSE
        np.testing.assert_allclose(sample["salient_point"], [0.3, 0.2, 0.0], atol=1e-7)
    assert int(last["next_mode"]) == TERMINATE and last["target_gripper"] == 0.0
    np.testing.assert_allclose(last["proprio"], np.r_[measured_pose(10), 0.1], atol=1e-7)

    stats = ks.stats()
    np.testing.assert_allclose(stats["target_position"]["max"], [0.3, 0.2, 0.5], atol=1e-7)
    np.testing.assert_allclose(stats["target_gripper"]["mean"], [2 / 3], atol=1e-6)
    assert set(stats["proprio"]) == {"min", "max", "mean", "std"} and stats["proprio"]["std"].shape == (8,)


def expected_delta(to: np.ndarray, frm: np.ndarray) -> np.ndarray:
    return np.r_[to[:3] - frm[:3], quat_to_rotvec(quat_multiply(to[3:], quat_conjugate(frm[3:])))]


def test_dense_samples_actions_and_modes(tmp_path: Path) -> None:
    path = tmp_path / "hand"
    write_hand_built(path)
    ds = DenseSamples(path, cameras=("wrist", "base1"), horizon=4)
    assert len(ds) == 5  # steps 5..9
    dataset = open_dataset(path)
    start = ds[0]  # t = 5, the first step of the dense segment
    assert start["images"].shape == (2, H, W, 3) and start["images"].dtype == np.uint8
    np.testing.assert_array_equal(start["images"][0], dataset.episode(0)["rgb/wrist"][5])
    np.testing.assert_array_equal(start["images"][1], dataset.episode(0)["rgb/base1"][5])
    assert start["proprio"].shape == (8,) and start["proprio"].dtype == np.float32
    assert start["actions"].shape == (4, 7) and start["actions"].dtype == np.float32
    assert start["modes"].shape == (4,) and start["modes"].dtype == np.int64
    # k = 0 is relative to the measured pose at t; then target-to-target: +0.1 m x, +0.05 rad yaw.
    np.testing.assert_allclose(start["actions"][0, :6], expected_delta(target_pose(5), measured_pose(5)), atol=1e-6)
    np.testing.assert_allclose(start["actions"][0, :6], [0.01, -0.02, 0, 0, 0, 0.1], atol=1e-6)
    for k in (1, 2, 3):
        np.testing.assert_allclose(start["actions"][k, :6], [0.1, 0, 0, 0, 0, 0.05], atol=1e-6)
    np.testing.assert_allclose(start["actions"][:, 6], [0.25, 0.30, 0.35, 0.40], atol=1e-6)
    np.testing.assert_array_equal(start["modes"], [DENSE] * 4)

    middle = ds[1]  # t = 6: k = 0 is target 6 relative to target 5
    np.testing.assert_allclose(middle["actions"][0, :6], [0.1, 0, 0, 0, 0, 0.05], atol=1e-6)

    end = ds[4]  # t = 9: steps 9, 10, 11, then past the end
    np.testing.assert_allclose(end["actions"][:3, :6], np.tile([0.1, 0, 0, 0, 0, 0.05], (3, 1)), atol=1e-6)
    np.testing.assert_array_equal(end["actions"][3], [0, 0, 0, 0, 0, 0, np.float32(0.55)])
    np.testing.assert_allclose(end["actions"][:, 6], [0.45, 0.50, 0.55, 0.55], atol=1e-6)
    np.testing.assert_array_equal(end["modes"], [KEYPOSE, TERMINATE, TERMINATE, TERMINATE])

    stats = ds.action_stats()
    assert all(stats[k].shape == (7,) and stats[k].dtype == np.float32 for k in ("min", "max", "mean", "std"))
    assert stats["max"][0] == pytest.approx(0.1, abs=1e-6) and stats["min"][0] == pytest.approx(0.0, abs=1e-6)
    assert ds.stats()["proprio"]["mean"].shape == (8,)
    with pytest.raises(ValueError, match="not in dataset cameras"):
        DenseSamples(path, cameras=("head",))
    with pytest.raises(IndexError, match="out of range"):
        DenseSamples(path, episodes=[3])


def test_dense_segment_starts_where_the_mode_changes(tmp_path: Path) -> None:
    """Without a new segment index, the first dense step still starts from the measured pose."""
    path = tmp_path / "hand"
    write_hand_built(path, segments=[0] * T_HAND)
    start = DenseSamples(path, horizon=2)[0]
    np.testing.assert_allclose(start["actions"][0, :6], [0.01, -0.02, 0, 0, 0, 0.1], atol=1e-6)
    np.testing.assert_allclose(start["actions"][1, :6], [0.1, 0, 0, 0, 0, 0.05], atol=1e-6)


def test_dense_samples_of_every_step_for_the_dp_baseline(tmp_path: Path) -> None:
    """all_steps: a sample per step, one run of target-to-target deltas, keypose labels read as dense."""
    path = tmp_path / "hand"
    write_hand_built(path)
    ds = DenseSamples(path, horizon=3, all_steps=True)
    assert len(ds) == T_HAND
    first = ds[0]  # only the very first step starts from the measured pose
    np.testing.assert_allclose(first["actions"][0, :6], expected_delta(target_pose(0), measured_pose(0)), atol=1e-6)
    for t in (1, 5, 9):  # across the keypose -> dense boundary too
        np.testing.assert_allclose(ds[t]["actions"][0, :6], [0.1, 0, 0, 0, 0, 0.05], atol=1e-6)
    all_modes = np.concatenate([ds[t]["modes"] for t in range(len(ds))])
    assert KEYPOSE not in all_modes and DENSE in all_modes and TERMINATE in all_modes


def test_readers_on_random_dataset_cover_every_episode(tmp_path: Path) -> None:
    path = tmp_path / "data"
    recorded = write_random_dataset(path)
    ds = DenseSamples(path, horizon=3)
    assert len(ds) == sum(sum(a["mode"] == "dense" for _, a in steps) for steps in recorded)
    for i in range(len(ds)):
        sample = ds[i]
        assert sample["images"].shape == (3, H, W, 3) and np.all(np.isfinite(sample["actions"]))
    ks = KeyposeSamples(path, episodes=[1])
    assert len(ks) == 2  # segments of 2 and 2 steps: floor(0.4) = 0 extra each


@pytest.mark.parametrize("all_steps", [False, True])
def test_preloaded_samples_are_the_samples_read_from_zarr(tmp_path: Path, all_steps: bool) -> None:
    """preload=True only changes where the frames come from: every sample is equal, and the
    bytes it says it holds are the frames of the sample steps."""
    path = tmp_path / "data"
    write_random_dataset(path)
    lazy, held = (
        DenseSamples(path, horizon=3, all_steps=all_steps),
        DenseSamples(path, horizon=3, all_steps=all_steps, preload=True),
    )
    assert len(lazy) == len(held) > 0
    for i in range(len(lazy)):
        a, b = lazy[i], held[i]
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    assert held.preload_bytes() == len(held) * 3 * H * W * 3
    lazy_k, held_k = (
        KeyposeSamples(path, temporal_augmentation=0.5),
        KeyposeSamples(path, temporal_augmentation=0.5, preload=True),
    )
    assert len(lazy_k) == len(held_k) > 0
    for i in range(len(lazy_k)):
        for key, value in lazy_k[i].items():
            np.testing.assert_array_equal(value, held_k[i][key])
    assert held_k.preload_bytes() > 0


# --------------------------------------------------------------------------- homer replay / homer info


def run_cli(argv: list[str]) -> int:
    from homer.clients.sim import info, replay

    parser = argparse.ArgumentParser(prog="homer")
    sub = parser.add_subparsers(dest="command", required=True)
    replay.register(sub)
    info.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_replay_writes_playable_mp4(tmp_path: Path) -> None:
    import imageio.v2 as imageio

    path = tmp_path / "data"
    write_random_dataset(path)
    out = tmp_path / "videos" / "ep1.mp4"
    assert (
        run_cli(["replay", str(path), "--episode", "1", "--out", str(out), "--fps", "5", "--cameras", "wrist,base1"])
        == 0
    )
    with imageio.get_reader(out) as reader:
        frames = [frame for frame in reader]
        assert reader.get_meta_data()["fps"] == pytest.approx(5.0)
    assert len(frames) == 5
    # two 20-px views at scale 2 = 80 px wide; 32 px of image + 40 px of caption = 72 -> padded to 80
    assert frames[0].shape == (80, 80, 3)
    assert run_cli(["replay", str(path), "--episode", "7", "--out", str(out)]) == 2


def test_info_prints_counts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "data"
    write_random_dataset(path)
    assert run_cli(["info", str(path), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["format_version"] == FORMAT_VERSION and summary["episodes"] == 2
    assert summary["cameras"] == list(CAMERAS) and summary["image_size"] == [H, W]
    assert summary["steps_total"] == 12 and summary["steps_mean"] == 6.0
    assert summary["tasks"] == {"cube": 1, "drawer": 1} and summary["success_share"] == 0.5
    # modes cycle keypose, dense, terminate: 7 steps -> 3/2/2, 5 steps -> 2/2/1
    assert summary["mode_shares"] == pytest.approx(
        {"keypose": 5 / 12, "dense": 4 / 12, "terminate": 3 / 12, "base_keypose": 0.0}
    )
    assert summary["keyposes_per_episode"] == {"mean": 2.0, "min": 2, "max": 2}
    assert run_cli(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "episodes        2" in text and "12 total, 6.0 mean" in text and "cube: 1, drawer: 1" in text
    assert run_cli(["info", str(tmp_path / "nothing")]) == 2
    assert "no dataset" in capsys.readouterr().err


def test_info_reports_a_seed_recorded_twice(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "data"
    write_random_dataset(path)  # cube seed 0, drawer seed 1
    rng = np.random.default_rng(1)
    with make_writer(path).episode(task="cube", seed=0) as ep:  # cube seed 0 again, as an appending rerun did
        for t in range(3):
            ep.add_step(*random_step(rng, t, mode=POLICY_MODE_NAMES[0], segment=0, fx=50.0))
    assert run_cli(["info", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["repeated_seeds"] == {"cube": [0]}
    assert run_cli(["info", str(path)]) == 0
    assert "WARNING         cube: seeds recorded more than once: 0" in capsys.readouterr().out
