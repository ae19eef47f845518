"""``homer annotate`` as a person uses it, through its session API: default segments of a teleoperated
recording and of scripted demonstrations, marking, clicking salient points, saving annotation
versions (the recording kept), resuming, and what training refuses until the labels are whole."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
from homer.clients.annotate.defaults import default_segments, initial_labels
from homer.clients.annotate.picking import nearest_point_to_ray, project_to_pixel
from homer.clients.annotate.render import MARKER_RGB
from homer.clients.annotate.session import AnnotationSession
from homer.clients.annotate.timeline import ARM, BASE, EpisodeLabels, Segment
from homer.clients.sim.collect import CollectConfig, collect

from homer.cli import main
from homer_policy.data.readers import DENSE, KEYPOSE, TERMINATE, KeyposeSamples
from homer_policy.data.store import DatasetError, DatasetWriter, open_dataset, write_annotation_version

HZ = 10.0
CAMERA_POSITION_WORLD = np.array([0.6, 0.0, 1.0])
INTRINSICS = np.array([[20.0, 0.0, 15.5], [0.0, 20.0, 15.5], [0.0, 0.0, 1.0]])


def exit_code(argv: list[str]) -> int:
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def looking_down() -> np.ndarray:
    """world_from_camera of a camera above the table looking straight down (OpenCV axes:
    x_c = world x, y_c = -world y, z_c = -world z)."""
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]).T
    pose[:3, 3] = CAMERA_POSITION_WORLD
    return pose


def table_cloud() -> np.ndarray:
    """(64, 6): an 8 x 8 grid of points on the table (z = 0), 4 cm apart, around x = 0.6 m."""
    xs, ys = np.meshgrid(0.46 + 0.04 * np.arange(8), -0.14 + 0.04 * np.arange(8))
    xyz = np.c_[xs.ravel(), ys.ravel(), np.zeros(64)]
    return np.c_[xyz, np.full((64, 3), 0.5)].astype(np.float32)


def teleop_trajectory() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A teleoperated pick, 40 steps: the base drives the hand 0.5 m (steps 0-11, the arm riding
    along), the hand approaches slowly, closes at step 18, lifts slowly, the arm alone carries the
    cube 0.5 m (steps 24-33), then everything stays still. Commanded positions world (T, 3),
    gripper commands (T,), base poses (T, 3)."""
    speeds = np.r_[np.full(12, 0.05), np.full(12, 0.002), np.full(10, 0.05), np.zeros(5)]  # m per step
    x = np.r_[0.0, np.cumsum(speeds)]
    positions = np.c_[x, np.zeros(40), np.full(40, 0.3)]
    positions[18:24, 2] += 0.002 * np.arange(1, 7)
    positions[24:, 2] = positions[23, 2]
    gripper = (np.arange(40) >= 18).astype(float)
    base = np.zeros((40, 3))
    base[:13, 0] = x[:13] - 0.5
    base[13:, 0] = base[12, 0]
    return positions, gripper, base


def write_teleop_recording(path: Path, episodes: int = 2) -> None:
    """``episodes`` copies of the teleoperated pick, recorded as a teleop recorder does (every step
    dense, segment 0, no keyposes, ``annotated: False``), with the table cloud at every step."""
    positions, gripper, base = teleop_trajectory()
    writer = DatasetWriter(path, cameras=("base1",), image_size=(32, 32), control_hz=HZ, num_points=64)
    cloud = table_cloud()
    for seed in range(episodes):
        with writer.episode("cube", seed, attrs={"source": "teleop", "annotated": False}) as ep:
            for t in range(40):
                pose = np.r_[positions[t], 0.0, 1.0, 0.0, 0.0]
                obs = {
                    "rgb": {"base1": np.full((32, 32, 3), 90, np.uint8)},
                    "depth": {"base1": np.ones((32, 32), np.float32)},
                    "intrinsics": {"base1": INTRINSICS},
                    "world_from_camera": {"base1": looking_down()},
                    "point_cloud": cloud,
                    "ee_pose_world": pose,
                    "ee_pose_base": pose,
                    "gripper_opening": gripper[t],
                    "base_pose": base[t],
                    "q": np.zeros(10),
                }
                ep.add_step(obs, {"ee_target_world": pose, "gripper": gripper[t], "mode": "dense", "segment": 0})
            ep.set_success(True)


@pytest.fixture(scope="module")
def scripted(tmp_path_factory) -> Path:
    """Two real scripted cube demonstrations (32 px images, 256 points)."""
    path = tmp_path_factory.mktemp("scripted") / "cube"
    config = CollectConfig(task="cube", out=path, episodes=2, image_size=32, num_points=256)
    assert collect(config) == 0
    return path


@pytest.fixture
def scripted_copy(scripted, tmp_path) -> Path:
    copy = tmp_path / "cube"
    shutil.copytree(scripted, copy)
    return copy


@pytest.fixture
def teleop(tmp_path) -> Path:
    path = tmp_path / "teleop"
    write_teleop_recording(path)
    return path


def modes_of(labels: EpisodeLabels) -> list[int]:
    return [s.mode for s in labels.segments]


def test_default_segments_of_a_teleoperated_pick() -> None:
    positions, gripper, base = teleop_trajectory()
    targets = np.c_[positions, np.tile([0.0, 1.0, 0.0, 0.0], (40, 1))]
    labels = default_segments(targets, gripper, base, HZ)
    assert modes_of(labels) == [KEYPOSE, DENSE, KEYPOSE, TERMINATE]
    drive, grasp, carry, still = labels.segments
    assert drive.start == 0 and abs(drive.end - 12) <= 1 and drive.kind == BASE  # the arm rode along
    assert grasp.start <= 13 and grasp.end >= 23 and grasp.start < 18 < grasp.end  # slow approach + lift
    assert carry.kind == ARM and abs(carry.end - 34) <= 1
    assert still.end == 40 and still.start >= 33
    assert not any(s.has_point for s in labels.keyposes)
    arrays = labels.arrays(targets, gripper)
    np.testing.assert_array_equal(arrays["target_pose_world"][0], targets[drive.end - 1])
    assert arrays["gripper"][1] == 1.0 and arrays["kind"].tolist() == [BASE, ARM]
    # a recording without any motion: one terminate-ended dense run, no keypose
    still_labels = default_segments(np.tile(targets[:1], (10, 1)), np.zeros(10), np.zeros((10, 3)), HZ)
    assert not still_labels.keyposes and still_labels.segments[-1].mode == TERMINATE


def test_scripted_demonstrations_default_to_their_own_labels(scripted) -> None:
    for episode in open_dataset(scripted):
        labels = initial_labels(episode)
        arrays = labels.arrays(episode["action/ee_target_world"][:], episode["action/gripper"][:])
        np.testing.assert_array_equal(arrays["mode"], episode["action/mode"][:])
        table = episode.keyposes()
        for name in ("start_step", "end_step", "target_pose_world", "gripper", "salient_point_world"):
            np.testing.assert_allclose(arrays[name], table[name], err_msg=name)
        assert labels.segments[-1].mode == TERMINATE and not any(s.done for s in labels.keyposes)


def test_marking_splitting_and_merging_keep_the_steps_covered() -> None:
    labels = EpisodeLabels(20, (Segment(0, 20, DENSE),))
    labels = labels.mark(0, 8, "keypose", "base").mark(8, 15, "keypose").mark(18, 20, "terminate")
    assert [(s.start, s.end, s.mode, s.kind) for s in labels.segments] == [
        (0, 8, KEYPOSE, BASE),
        (8, 15, KEYPOSE, ARM),
        (15, 18, DENSE, ARM),
        (18, 20, TERMINATE, ARM),
    ]
    labels = labels.with_keypose(1, salient_point_world=(1.0, 2.0, 3.0), done=True)
    shorter = labels.mark(12, 16, "dense")  # the keypose keeps its start, its point and done flag
    assert shorter.keyposes[1].end == 12 and shorter.keyposes[1].done
    split = labels.split(11)
    assert [s.start for s in split.keyposes] == [0, 8, 11] and not split.keyposes[2].done
    assert split.merge(1).keyposes[1] == labels.keyposes[1]  # segment positions: the keypose at 8 is 1
    with pytest.raises(ValueError, match="already starts"):
        labels.split(8)
    with pytest.raises(ValueError, match="0 <= start < end"):
        labels.mark(5, 25, "dense")


def test_a_click_ray_picks_the_cloud_point_nearest_to_it_and_the_marker_lands_on_it() -> None:
    cloud = table_cloud()
    target = cloud[27, :3].astype(np.float64)
    direction = (target + [0.004, -0.003, 0.0]) - CAMERA_POSITION_WORLD  # a few mm off the point
    assert nearest_point_to_ray(cloud[:, :3], CAMERA_POSITION_WORLD, direction) == 27
    # of two points on the ray the front one is picked; a ray missing everything gets the closest
    stacked = np.vstack([cloud[:, :3], target + [0, 0, 0.05]])
    assert nearest_point_to_ray(stacked, CAMERA_POSITION_WORLD, target - CAMERA_POSITION_WORLD) == 64
    assert nearest_point_to_ray(cloud[:, :3], [0.46, -0.14, 1.0], [0.0, 0.0, 1.0]) == 0
    u, v = project_to_pixel(target, INTRINSICS, looking_down())
    expected = INTRINSICS[:2, 2] + 20.0 * np.array([target[0] - 0.6, -target[1]]) / 1.0
    np.testing.assert_allclose((u, v), expected)
    assert project_to_pixel([0.6, 0.0, 1.5], INTRINSICS, looking_down()) is None  # behind the camera


def test_a_teleop_recording_is_annotated_saved_as_versions_and_resumed(teleop, capsys) -> None:
    with pytest.raises(DatasetError, match="never annotated: ep_000000, ep_000001"):
        KeyposeSamples(teleop)
    session = AnnotationSession(teleop)
    assert session.episode.name == "ep_000000" and len(session.keyposes) == 2
    assert session.progress().text() == "2 of 2 episodes left, 4 of 4 keyposes left"
    # the person widens the grasp's dense segment by one step and clicks the first keypose's point
    session.set_frame(11)
    session.range_from_frame()
    session.set_frame(13)
    session.range_to_frame()
    session.mark_range("dense")
    assert session.labels.keyposes[0].end == 11
    session.select_keypose(0)
    target = table_cloud()[27, :3].astype(np.float64)
    picked = session.click_ray(CAMERA_POSITION_WORLD, target + [0.003, 0.002, 0.0] - CAMERA_POSITION_WORLD)
    np.testing.assert_array_equal(picked, target)
    view = session.camera_views()["base1"]
    marker = np.argwhere((view == MARKER_RGB).all(axis=2))
    u, v = project_to_pixel(target, INTRINSICS, looking_down())
    factor = view.shape[0] // 32
    np.testing.assert_allclose(
        marker.mean(axis=0)[::-1], [(u + 0.5) * factor - 0.5, (v + 0.5) * factor - 0.5], atol=1.0
    )
    assert session.save() == 1

    episode = open_dataset(teleop).episode(0)
    assert episode.annotation_versions() == [1]
    assert (episode["action/mode"][:] == DENSE).all() and (episode["action/segment"][:] == 0).all()  # original kept
    assert episode.modes()[10] == KEYPOSE and episode.modes()[11] == DENSE
    attrs = episode.annotation_attrs()
    assert attrs["created_by"] == "homer annotate" and attrs["based_on"] == 0 and attrs["done"] == [True, False]
    assert attrs["complete"] is False and attrs["created"].endswith("+00:00")
    with pytest.raises(DatasetError, match=r"ep_000000 \(keyposes 1\)") as refused:
        KeyposeSamples(teleop)
    assert "never annotated: ep_000001" in str(refused.value)

    # reopened: resumes at the half-done episode with its first point kept, and says what is left
    again = AnnotationSession(teleop)
    assert again.episode.name == "ep_000000"
    assert again.keyposes[0].done and again.keyposes[0].salient_point_world == tuple(target)
    assert again.progress().text() == "2 of 2 episodes left, 3 of 4 keyposes left"
    again.select_keypose(1)
    again.set_salient_point(table_cloud()[3, :3])
    assert again.save() == 2
    assert open_dataset(teleop).episode(0).annotation_attrs() | {"created": None} == {
        "done": [True, True],
        "complete": True,
        "created_by": "homer annotate",
        "created": None,
        "based_on": 1,
    }
    again.next_episode()
    assert again.episode.name == "ep_000001" and again.progress().episodes_left == 1
    with pytest.raises(ValueError, match="has 2"):
        again.select_keypose(2)


def test_training_refuses_a_keypose_without_its_point_then_trains_on_the_annotation(scripted_copy, capsys) -> None:
    session = AnnotationSession(scripted_copy)
    session.accept()
    assert session.save() == 1 and session.progress().episodes_left == 1
    session.next_episode()  # the second demonstration gets an extra base keypose, not yet clicked
    session.mark(session.labels.keyposes[0].end, session.labels.keyposes[0].end + 6, "keypose", "base")
    session.save()
    episode = open_dataset(scripted_copy).episode(1)
    assert episode.keyposes()["kind"].tolist() == [ARM, BASE] and episode.annotation_attrs()["complete"] is False
    run = ["train", "keypose", "--data", str(scripted_copy), "--out", str(scripted_copy.parent / "run")]
    run += ["--steps", "2", "--batch-size", "2", "--threads", "1", "--no-progress", "--num-points", "64"]
    assert exit_code(run) == 2
    err = capsys.readouterr().err
    assert "ep_000001 (keyposes 1)" in err and "homer annotate" in err and "ep_000000" not in err

    session.select_keypose(1)
    session.click_ray(*_ray_through(session.keypose_cloud()[5, :3]))
    session.accept()
    assert session.save() == 2 and session.progress().text() == "0 of 2 episodes left, 0 of 3 keyposes left"
    assert exit_code(run) == 0
    assert "homer train keypose: step 2" in capsys.readouterr().out
    assert len(KeyposeSamples(scripted_copy)) > 0


def _ray_through(point_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    origin = np.asarray(point_world) + [0.0, 0.0, 1.0]
    return origin, np.asarray(point_world) - origin


def test_an_annotation_version_with_bad_labels_is_refused_and_nothing_is_written(teleop) -> None:
    episode = open_dataset(teleop).episode(0)
    labels = initial_labels(episode).mark(0, 5, "keypose")
    arrays = labels.arrays(episode["action/ee_target_world"][:], episode["action/gripper"][:])
    mode, segment = arrays.pop("mode"), arrays.pop("segment")
    with pytest.raises(DatasetError, match=r"mode must be \(40,\)"):
        write_annotation_version(teleop, "ep_000000", mode[:-1], segment, arrays)
    dense = mode.copy()
    dense[:5] = DENSE
    with pytest.raises(DatasetError, match=r"keypose 0 \[0, 5\) must lie in \[0, 40\) on keypose steps only"):
        write_annotation_version(teleop, "ep_000000", dense, segment, arrays)
    with pytest.raises(DatasetError, match="kind must be one of"):
        write_annotation_version(teleop, "ep_000000", mode, segment, {**arrays, "kind": arrays["kind"] + 3})
    assert open_dataset(teleop).episode(0).annotation_versions() == []
