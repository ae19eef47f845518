"""Training samples for the two HoMeR policies, read from a dataset store (numpy only).

``KeyposeSamples``: observations in the first part of each keypose segment, labelled with its
target; ``DenseSamples``: each dense step, labelled with the next ``horizon`` world-frame deltas of
the commanded targets (``SCHEMA.md`` has the formulas). Small per-episode arrays load once; images
and clouds load per sample, or all at construction with ``preload=True`` (``preload_bytes()``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from homer_client.geometry import (
    planar_delta,
    quat_canonical,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_rotvec,
)
from homer_client.vocabulary import ControlForm, ObsKey, PolicyMode, dense_action_dim, proprio_vector

from homer_policy.data.store import Dataset, DatasetError, Episode, episodes_control, open_dataset

__all__ = ["KEYPOSE", "DENSE", "TERMINATE", "KeyposeSamples", "DenseSamples", "array_stats", "check_annotated"]

# The modes' labels, as the dataset stores them (``action/mode``) and the models' mode heads predict them.
KEYPOSE, DENSE, TERMINATE = PolicyMode.KEYPOSE.label, PolicyMode.DENSE.label, PolicyMode.TERMINATE.label
BASE_KEYPOSE = PolicyMode.BASE_KEYPOSE.label

PROMPTED_POINT_KEY = "keypoints/prompted_point_world"
"""Optional (T, 3) array written by ``homer keypoints annotate``: the point a keypoint backend
gave for the episode's prompt at each keypose step, world (m); NaN where it gave none."""


def array_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension ``min``/``max``/``mean``/``std`` (float32) over the first axis of ``values``.

    ``std`` is the population standard deviation, not floored; normalisers guard small values.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] == 0:
        raise ValueError("cannot compute statistics of zero samples")
    return {
        "min": values.min(axis=0).astype(np.float32),
        "max": values.max(axis=0).astype(np.float32),
        "mean": values.mean(axis=0).astype(np.float32),
        "std": values.std(axis=0).astype(np.float32),
    }


@dataclass(frozen=True)
class _EpisodeArrays:
    """The small arrays of one episode, in memory."""

    episode: Episode
    ee_pose_world: np.ndarray  # (T, 7) measured
    gripper_opening: np.ndarray  # (T,)
    ee_target_world: np.ndarray  # (T, 7) commanded
    action_gripper: np.ndarray  # (T,)
    mode: np.ndarray  # (T,) int64
    segment: np.ndarray  # (T,) int64
    keyposes: dict[str, np.ndarray]
    prompted_point_world: np.ndarray  # (T, 3), NaN where the dataset has no prompted point
    base_pose: np.ndarray  # (T, 3) measured, world
    ee_pose_base: np.ndarray  # (T, 7) measured
    base_target: np.ndarray | None  # (T, 3) commanded, world (decoupled episodes)
    ee_target_base: np.ndarray | None  # (T, 7) commanded, base frame (decoupled episodes)

    @classmethod
    def load(cls, episode: Episode) -> _EpisodeArrays:
        T = int(episode["action/mode"].shape[0])
        prompted = episode.get(PROMPTED_POINT_KEY)
        if prompted is not None and tuple(prompted.shape) != (T, 3):
            raise DatasetError(
                f"episode {episode.name}: {PROMPTED_POINT_KEY} has shape {tuple(prompted.shape)}, expected ({T}, 3); "
                "annotate it again (homer keypoints annotate --overwrite)"
            )
        decoupled: dict[str, np.ndarray | None] = {"action/base_target": None, "action/ee_target_base": None}
        if episode.control() is ControlForm.BASE_ARM:
            for key in decoupled:
                if episode.get(key) is None:
                    raise DatasetError(f"episode {episode.name} is a base_arm recording without {key}")
                decoupled[key] = np.asarray(episode[key][:], dtype=np.float64)
        return cls(
            episode=episode,
            ee_pose_world=np.asarray(episode[ObsKey.EE_POSE_WORLD][:], dtype=np.float64),
            gripper_opening=np.asarray(episode[ObsKey.GRIPPER_OPENING][:], dtype=np.float64),
            ee_target_world=np.asarray(episode["action/ee_target_world"][:], dtype=np.float64),
            action_gripper=np.asarray(episode["action/gripper"][:], dtype=np.float64),
            mode=np.asarray(episode.modes(), dtype=np.int64),
            segment=np.asarray(episode.segments(), dtype=np.int64),
            keyposes=episode.keyposes(),
            prompted_point_world=(
                np.full((T, 3), np.nan) if prompted is None else np.asarray(prompted[:], dtype=np.float64)
            ),
            base_pose=np.asarray(episode[ObsKey.BASE_POSE][:], dtype=np.float64),
            ee_pose_base=np.asarray(episode[ObsKey.EE_POSE_BASE][:], dtype=np.float64),
            base_target=decoupled["action/base_target"],
            ee_target_base=decoupled["action/ee_target_base"],
        )

    @property
    def num_steps(self) -> int:
        return int(self.mode.shape[0])

    def proprio(self, step: int) -> np.ndarray:
        """(8,) float32 proprioception (``vocabulary.PROPRIO_NAMES``) measured at ``step``."""
        return proprio_vector(self.ee_pose_world[step], self.gripper_opening[step])

    def mode_after(self, step: int) -> int:
        """Mode label of ``step`` (``TERMINATE`` at or past the end of the episode)."""
        return int(self.mode[step]) if step < self.num_steps else TERMINATE


def _resolve(source: str | os.PathLike[str] | Dataset, episodes: list[int] | None) -> tuple[Dataset, list[int]]:
    dataset = source if isinstance(source, Dataset) else open_dataset(source)
    if episodes is None:
        chosen = list(range(len(dataset)))
    else:
        chosen = [int(i) for i in episodes]
        bad = [i for i in chosen if not 0 <= i < len(dataset)]
        if bad:
            raise IndexError(f"episodes {bad} out of range: dataset {dataset.path} has {len(dataset)} episodes")
    return dataset, chosen


def check_annotated(dataset: Dataset, episodes: list[int], salient_points: bool = True) -> None:
    """Raise ``DatasetError`` naming the episodes a policy cannot learn from yet: recordings never
    annotated (``Episode.needs_annotation``: teleoperation is all dense until a person marks its
    keyposes) and, with ``salient_points``, keypose segments without a salient point (NaN)."""
    never: list[str] = []
    lacking: list[str] = []
    for episode in (dataset.episode(i) for i in episodes):
        if episode.needs_annotation():
            never.append(episode.name)
        elif salient_points:
            salient = episode.keyposes()["salient_point_world"]
            rows = np.flatnonzero(~np.isfinite(salient).all(axis=1))
            if rows.size:
                lacking.append(f"{episode.name} (keyposes {', '.join(str(int(k)) for k in rows)})")
    problems = []
    if never:
        problems.append(f"episodes never annotated: {', '.join(never)}")
    if lacking:
        problems.append(f"keypose segments without a salient point: {'; '.join(lacking)}")
    if problems:
        raise DatasetError(
            f"dataset {dataset.path} is not ready for training: {'; and '.join(problems)}; "
            f"mark the segments and click the salient points with `homer annotate {dataset.path}`"
        )


def _relative_rotvec(q_to: np.ndarray, q_from: np.ndarray) -> np.ndarray:
    """World-frame rotation vector of ``R_to R_from^T`` (the rotation taking ``q_from`` to ``q_to``)."""
    return quat_to_rotvec(quat_multiply(quat_normalize(q_to), quat_conjugate(quat_normalize(q_from))))


def _read_steps(episode: Episode, key: str, steps: set[int]) -> dict[int, np.ndarray]:
    """``episode[key]`` at ``steps`` (one read of the whole array), as ``{step: array}``."""
    if not steps:
        return {}
    values = np.asarray(episode[key][:])
    return {t: values[t].copy() for t in sorted(steps)}


def _steps_per_episode(index: list[tuple[int, ...]], num_episodes: int) -> list[set[int]]:
    """The steps each episode's samples are taken at (``index`` rows are ``(episode, step, ...)``)."""
    steps: list[set[int]] = [set() for _ in range(num_episodes)]
    for row in index:
        steps[row[0]].add(int(row[1]))
    return steps


class KeyposeSamples:
    """Keypose-policy samples: observation at a step of a keypose segment -> the segment's target.

    For a segment ``[s, e)`` (``n = e - s`` steps) the sample steps are ``s + j`` for
    ``j = 0 .. floor(temporal_augmentation * n)``: the start step plus every step within the
    first ``temporal_augmentation`` fraction of the interpolation (so ``n = 10`` at 0.2 gives
    3 samples), clipped to the segment. Every sample of a segment carries the same labels.

    A sample is a dict:

    - ``point_cloud`` float32 (N, 6): xyz world (m) + rgb [0, 1] at the sample step;
    - ``proprio`` float32 (8,): measured ee position world, ee quaternion wxyz world, gripper opening;
    - ``salient_point`` float32 (3,): the segment's salient point, world (m);
    - ``prompted_point`` float32 (3,): the point a keypoint backend named for the episode's
      prompt in this step's observation (``homer keypoints annotate``), world (m); NaN if the
      dataset has none for the step;
    - ``target_position`` float32 (3,), ``target_quaternion`` float32 (4,) wxyz with ``w >= 0``:
      the segment's end-effector target pose, world;
    - ``target_gripper`` float32 scalar in [0, 1];
    - ``next_mode`` int64 scalar: mode of step ``e`` (the first after the segment), ``TERMINATE`` if none.
    """

    def __init__(
        self,
        source: str | os.PathLike[str] | Dataset,
        episodes: list[int] | None = None,
        temporal_augmentation: float = 0.2,
        preload: bool = False,
    ) -> None:
        if not 0.0 <= temporal_augmentation <= 1.0:
            raise ValueError(f"temporal_augmentation is a fraction in [0, 1], got {temporal_augmentation}")
        self.dataset, self.episode_indices = _resolve(source, episodes)
        check_annotated(self.dataset, self.episode_indices)
        self.control = episodes_control(self.dataset.episode(i) for i in self.episode_indices)
        self.temporal_augmentation = float(temporal_augmentation)
        self._episodes = [_EpisodeArrays.load(self.dataset.episode(i)) for i in self.episode_indices]
        # (position in self._episodes, step, keypose row)
        index: list[tuple[int, int, int]] = []
        for e, arrays in enumerate(self._episodes):
            table = arrays.keyposes
            for k in range(table["start_step"].shape[0]):
                start, end = int(table["start_step"][k]), int(table["end_step"][k])
                extra = int(np.floor(self.temporal_augmentation * (end - start) + 1e-9))
                for j in range(min(extra, end - start - 1) + 1):
                    index.append((e, start + j, k))
        self._index = index
        self._clouds: list[dict[int, np.ndarray]] | None = None
        if preload:
            steps = _steps_per_episode(index, len(self._episodes))
            self._clouds = [
                _read_steps(arrays.episode, ObsKey.POINT_CLOUD, steps[e]) for e, arrays in enumerate(self._episodes)
            ]

    def preload_bytes(self) -> int:
        """Bytes of the point clouds of every sample step (what ``preload=True`` holds)."""
        steps = len({(e, t) for e, t, _ in self._index})
        if not steps:
            return 0
        e, t, _ = self._index[0]
        shape = self._episodes[e].episode[ObsKey.POINT_CLOUD].shape[1:]
        return steps * int(np.prod(shape)) * 4

    def __len__(self) -> int:
        return len(self._index)

    def keypose_row(self, i: int) -> int:
        """Sample ``i``'s keypose index within its episode (0: the episode's first keypose)."""
        return self._index[i][2]

    def prompted_fraction(self) -> float:
        """Share of the samples whose step has a prompted point (0 for a dataset never annotated)."""
        if not self._index:
            return 0.0
        found = [np.all(np.isfinite(self._episodes[e].prompted_point_world[t])) for e, t, _ in self._index]
        return float(np.mean(found))

    def _labels(self, e: int, k: int) -> dict[str, Any]:
        arrays = self._episodes[e]
        table = arrays.keyposes
        pose = table["target_pose_world"][k]
        return {
            "salient_point": table["salient_point_world"][k].astype(np.float32),
            "target_position": pose[:3].astype(np.float32),
            "target_quaternion": quat_canonical(quat_normalize(pose[3:])).astype(np.float32),
            "target_gripper": np.float32(table["gripper"][k]),
            "next_mode": np.int64(arrays.mode_after(int(table["end_step"][k]))),
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)} keypose samples)")
        e, step, k = self._index[i]
        arrays = self._episodes[e]
        cloud = self._clouds[e][step] if self._clouds is not None else arrays.episode[ObsKey.POINT_CLOUD][step]
        return {
            "point_cloud": np.asarray(cloud, dtype=np.float32),
            "proprio": arrays.proprio(step),
            "prompted_point": arrays.prompted_point_world[step].astype(np.float32),
            **self._labels(e, k),
        }

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """``array_stats`` over all samples of ``proprio``, ``salient_point``, ``target_position``, ``target_gripper``."""
        if not self._index:
            raise ValueError("no keypose samples: the chosen episodes have no keyposes")
        rows: dict[str, list[np.ndarray]] = {
            k: [] for k in ("proprio", "salient_point", "target_position", "target_gripper")
        }
        for e, step, k in self._index:
            labels = self._labels(e, k)
            rows["proprio"].append(self._episodes[e].proprio(step))
            for key in ("salient_point", "target_position"):
                rows[key].append(labels[key])
            rows["target_gripper"].append(np.atleast_1d(labels["target_gripper"]))
        return {key: array_stats(np.stack(values)) for key, values in rows.items()}


class DenseSamples:
    """Dense-policy samples: images at a dense step t -> the next ``horizon`` actions.

    With commanded targets ``(p_s, R_s)`` = ``action/ee_target_world`` of step ``s``, the action
    row ``k`` (step ``s = t + k``) is

    - delta position world ``p_s - p_{s-1}`` (m) and delta rotation vector world
      ``rotvec(R_s R_{s-1}^T)`` (rad), where for ``s - 1`` before the first step of t's dense
      segment (the run of consecutive steps sharing t's ``segment`` index and mode) the previous
      target is the *measured* ``ee_pose_world`` at step t;
    - the absolute commanded gripper of step ``s``.

    Past the end of the episode rows are zero deltas with the last gripper command. ``modes[k]``
    is the mode of step ``t + k + 1`` (``TERMINATE`` past the end).

    A sample is a dict: ``images`` uint8 (n_cams, H, W, 3), ``proprio`` float32 (8,) (as in
    ``KeyposeSamples``), ``actions`` float32 (horizon, 7), ``modes`` int64 (horizon,).

    Decoupled (``base_arm``) recordings give rows of 10 (``control``, ``action_dim``): the base
    target's ``geometry.planar_delta`` from the previous one (x, y in its frame, theta), then the
    deltas above of ``action/ee_target_base`` in the base frame (the previous *measured* base
    pose and ``ee_pose_base`` before a segment), then the gripper.

    ``all_steps=True`` is the DP (WBC) baseline's view of a demonstration: a sample at *every*
    step, the whole episode as one run of per-step deltas (keypose interpolation steps included),
    and ``keypose`` mode labels read as ``dense`` (the baseline has no keypose policy to hand to).
    """

    def __init__(
        self,
        source: str | os.PathLike[str] | Dataset,
        episodes: list[int] | None = None,
        cameras: tuple[str, ...] = ("base1", "base2", "wrist"),
        horizon: int = 16,
        all_steps: bool = False,
        preload: bool = False,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.all_steps = bool(all_steps)
        self.dataset, self.episode_indices = _resolve(source, episodes)
        if not self.all_steps:  # the DP baseline reads whole episodes, whatever their labels
            check_annotated(self.dataset, self.episode_indices, salient_points=False)
        self.cameras = tuple(cameras)
        missing = [c for c in self.cameras if c not in self.dataset.meta.cameras]
        if not self.cameras or missing:
            raise ValueError(
                f"cameras {missing or list(self.cameras)} are not in dataset cameras {self.dataset.meta.cameras}"
            )
        self.horizon = int(horizon)
        self.control = episodes_control(self.dataset.episode(i) for i in self.episode_indices)
        self.action_dim = dense_action_dim(self.control)
        self._episodes = [_EpisodeArrays.load(self.dataset.episode(i)) for i in self.episode_indices]
        self._deltas: list[np.ndarray] = []  # per episode (T, action_dim - 1): row s = targets s relative to s-1
        self._segment_start: list[np.ndarray] = []  # per episode (T,): first step of the step's (segment, mode) run
        index: list[tuple[int, int]] = []
        for e, arrays in enumerate(self._episodes):
            T = arrays.num_steps
            deltas = np.zeros((T, self.action_dim - 1))
            for s in range(1, T):
                deltas[s] = self._delta(arrays, s, previous=None)
            starts = np.zeros(T, dtype=np.int64)
            for s in range(1, T):
                same_run = self.all_steps or (
                    arrays.segment[s] == arrays.segment[s - 1] and arrays.mode[s] == arrays.mode[s - 1]
                )
                starts[s] = starts[s - 1] if same_run else s
            self._deltas.append(deltas)
            self._segment_start.append(starts)
            steps = np.arange(T) if self.all_steps else np.flatnonzero(arrays.mode == DENSE)
            index.extend((e, int(t)) for t in steps)
        self._index = index
        self._images: list[dict[str, dict[int, np.ndarray]]] | None = None
        if preload:
            steps = _steps_per_episode(index, len(self._episodes))
            self._images = [
                {cam: _read_steps(arrays.episode, f"rgb/{cam}", steps[e]) for cam in self.cameras}
                for e, arrays in enumerate(self._episodes)
            ]

    def preload_bytes(self) -> int:
        """Bytes of the camera frames of every sample (what ``preload=True`` holds)."""
        if not self._index:
            return 0
        e, _ = self._index[0]
        frame = sum(int(np.prod(self._episodes[e].episode[f"rgb/{cam}"].shape[1:])) for cam in self.cameras)
        return len(self._index) * frame

    def __len__(self) -> int:
        return len(self._index)

    def _delta(self, arrays: _EpisodeArrays, s: int, previous: int | None) -> np.ndarray:
        """Step ``s``'s commanded targets relative to step ``s - 1``'s (``previous=None``) or, with
        ``previous=s``, to what was measured at ``s``: whole-body ``(dp, drotvec)`` world; base +
        arm ``(planar_delta of the base target, dp, drotvec of ee_target_base)``, base frame."""
        if self.control is ControlForm.WHOLE_BODY:
            target = arrays.ee_target_world[s]
            before = arrays.ee_target_world[s - 1] if previous is None else arrays.ee_pose_world[previous]
            return np.concatenate([target[:3] - before[:3], _relative_rotvec(target[3:], before[3:])])
        assert arrays.base_target is not None and arrays.ee_target_base is not None
        target, base = arrays.ee_target_base[s], arrays.base_target[s]
        if previous is None:
            before, base_before = arrays.ee_target_base[s - 1], arrays.base_target[s - 1]
        else:
            before, base_before = arrays.ee_pose_base[previous], arrays.base_pose[previous]
        return np.concatenate(
            [planar_delta(base, base_before), target[:3] - before[:3], _relative_rotvec(target[3:], before[3:])]
        )

    def _actions(self, e: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        arrays = self._episodes[e]
        T = arrays.num_steps
        grip = self.action_dim - 1
        actions = np.zeros((self.horizon, self.action_dim))
        steps = t + np.arange(self.horizon)
        inside = steps < T
        actions[inside, :grip] = self._deltas[e][steps[inside]]
        actions[inside, grip] = arrays.action_gripper[steps[inside]]
        actions[~inside, grip] = arrays.action_gripper[T - 1]
        if t == self._segment_start[e][t]:  # k = 0: step t - 1 precedes the segment
            actions[0, :grip] = self._delta(arrays, t, previous=t)
        modes = np.array([arrays.mode_after(int(s) + 1) for s in steps], dtype=np.int64)
        if self.all_steps:
            modes[(modes == KEYPOSE) | (modes == BASE_KEYPOSE)] = DENSE
        return actions.astype(np.float32), modes

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)} dense samples)")
        e, t = self._index[i]
        arrays = self._episodes[e]
        if self._images is not None:
            images = np.stack([self._images[e][cam][t] for cam in self.cameras])
        else:
            images = np.stack([np.asarray(arrays.episode[f"rgb/{cam}"][t]) for cam in self.cameras])
        actions, modes = self._actions(e, t)
        return {"images": images, "proprio": arrays.proprio(t), "actions": actions, "modes": modes}

    def stats(self) -> dict[str, dict[str, np.ndarray]]:
        """``array_stats`` of ``actions`` (over every row of every sample) and of ``proprio``."""
        if not self._index:
            raise ValueError("no dense samples: the chosen episodes have no dense steps")
        actions = np.concatenate([self._actions(e, t)[0] for e, t in self._index])
        proprio = np.stack([self._episodes[e].proprio(t) for e, t in self._index])
        return {"actions": array_stats(actions), "proprio": array_stats(proprio)}

    def action_stats(self) -> dict[str, np.ndarray]:
        """``array_stats`` of the action rows, over every row of every sample (padding included)."""
        return self.stats()["actions"]
