"""The on-disk HoMeR dataset: one zarr v3 store, one group per demonstration episode.

An episode is written under ``episodes/.incomplete-<uuid>`` and renamed into place and listed
only when complete, so a killed writer never leaves a listed partial episode and readers see
only listed ones. The schema (shapes, dtypes, frames) and the crash-safety protocol are in
``SCHEMA.md`` next to this file.
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from homer_client.vocabulary import POLICY_MODE_NAMES, ControlForm, ObsKey, PolicyMode
from zarr.storage import LocalStore

FORMAT_VERSION = 1
"""Version of the layout in SCHEMA.md; readers refuse any other (older or newer)."""

CREATED_BY = "homer_policy.data.store"
EPISODES_GROUP = "episodes"
INCOMPLETE_PREFIX = ".incomplete-"
LOCK_FILE = ".homer-lock"
_OWNER_LOCK = ".owner-lock"
_EPISODE_NAME = re.compile(r"^ep_(\d{6})$")

# Episode attrs written by the store; user attrs may not use these names.
RESERVED_EPISODE_ATTRS = frozenset({"task", "seed", "num_steps", "num_keyposes", "success"})
DECOUPLED_ACTION_KEYS = frozenset({"base_target", "ee_target_base"})
"""A decoupled (base + arm) step's action keys, stored as ``action/base_target`` (3,) world and
``action/ee_target_base`` (7,) in the frame of the base command (SCHEMA.md)."""


class DatasetError(ValueError):
    """A dataset path, its contents or the data given to the writer is not valid."""


class FormatVersionError(DatasetError):
    """The store was written with another ``format_version`` than this code reads."""


@dataclass(frozen=True)
class DatasetMeta:
    """Dataset-level attributes (the root group's ``zarr.json``)."""

    format_version: int
    cameras: tuple[str, ...]
    image_size: tuple[int, int]  # (H, W) pixels
    control_hz: float
    num_points: int
    created_by: str
    metadata: dict[str, Any] = field(default_factory=dict)

    def to_attrs(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "cameras": list(self.cameras),
            "image_size": list(self.image_size),
            "control_hz": self.control_hz,
            "num_points": self.num_points,
            "created_by": self.created_by,
            "metadata": self.metadata,
        }

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> DatasetMeta:
        return cls(
            format_version=int(attrs["format_version"]),
            cameras=tuple(attrs["cameras"]),
            image_size=(int(attrs["image_size"][0]), int(attrs["image_size"][1])),
            control_hz=float(attrs["control_hz"]),
            num_points=int(attrs["num_points"]),
            created_by=str(attrs["created_by"]),
            metadata=dict(attrs.get("metadata", {})),
        )


# --------------------------------------------------------------------------- helpers


def _jsonable(value: Any, what: str) -> Any:
    """``value`` with numpy scalars/arrays turned into JSON types; raises if not JSON-able."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, what) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, what) for v in value]
    try:
        json.dumps(value)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{what} must be JSON-serialisable, got {type(value).__name__}: {exc}") from None
    return value


def _read_root_attrs(path: Path) -> dict[str, Any]:
    """The root group's attrs, checked to be a HoMeR dataset of this ``FORMAT_VERSION``."""
    if not path.exists():
        raise FileNotFoundError(f"no dataset at {path}")
    if not (path / "zarr.json").is_file():
        raise DatasetError(f"{path} is not a HoMeR dataset (no zarr v3 'zarr.json' at its root)")
    try:
        root = zarr.open_group(LocalStore(path, read_only=True), mode="r")
    except Exception as exc:  # zarr raises several types for a malformed zarr.json
        raise DatasetError(f"{path} is not a HoMeR dataset (cannot open it as a zarr group: {exc})") from exc
    attrs = root.attrs.asdict()
    if "format_version" not in attrs or "episodes" not in attrs:
        raise DatasetError(f"{path} is a zarr group but not a HoMeR dataset (no 'format_version'/'episodes' attrs)")
    version = attrs["format_version"]
    if version != FORMAT_VERSION:
        raise FormatVersionError(
            f"dataset at {path} has format_version {version}, but this homer reads format_version "
            f"{FORMAT_VERSION}; re-collect it or use the homer release that wrote it"
        )
    return attrs


@contextlib.contextmanager
def _locked(lock_path: Path, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive ``flock`` on ``lock_path`` (created if missing); yields whether it was acquired."""
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)  # closing releases the lock


# --------------------------------------------------------------------------- reading


class Episode:
    """Lazy read access to one complete episode: arrays are zarr arrays, read on indexing.

    ``ep["rgb/base1"][t]`` reads one image; ``ep.attrs`` holds task, seed, num_steps,
    num_keyposes, success (``None`` if never set) and the user attrs given at recording.
    """

    def __init__(self, group: zarr.Group, name: str, meta: DatasetMeta) -> None:
        self._group = group
        self.name = name
        self.meta = meta
        self.attrs: dict[str, Any] = group.attrs.asdict()

    @property
    def num_steps(self) -> int:
        return int(self.attrs["num_steps"])

    @property
    def task(self) -> str:
        return str(self.attrs["task"])

    @property
    def seed(self) -> int:
        return int(self.attrs["seed"])

    @property
    def success(self) -> bool | None:
        return self.attrs["success"]

    def __len__(self) -> int:
        return self.num_steps

    def __getitem__(self, key: str) -> zarr.Array:
        """The zarr array at ``key`` (e.g. ``"rgb/wrist"``, ``"action/mode"``, ``"keyposes/gripper"``)."""
        try:
            node = self._group[key]
        except KeyError:
            raise KeyError(f"episode {self.name} has no array {key!r}; it has {self.keys()}") from None
        if not isinstance(node, zarr.Array):
            raise KeyError(f"{key!r} in episode {self.name} is a group, not an array")
        return node

    def get(self, key: str) -> zarr.Array | None:
        """The zarr array at ``key``, or ``None`` if the episode has none (optional arrays such as
        ``keypoints/prompted_point_world``)."""
        try:
            return self[key]
        except KeyError:
            return None

    def group_attrs(self, key: str) -> dict[str, Any]:
        """The attrs of the episode's group ``key`` (e.g. ``"keypoints"``: how it was annotated)."""
        node = self._group.get(key)
        if not isinstance(node, zarr.Group):
            raise KeyError(f"episode {self.name} has no group {key!r}")
        return node.attrs.asdict()

    def keys(self) -> list[str]:
        """Paths of every array in the episode, sorted."""
        return sorted(path for path, node in self._group.members(max_depth=None) if isinstance(node, zarr.Array))

    def intrinsics(self, camera: str, step: int) -> np.ndarray:
        """(3, 3) pinhole intrinsics of ``camera`` at ``step`` (stored (3, 3) if constant, else (T, 3, 3))."""
        arr = self[f"intrinsics/{camera}"]
        return np.asarray(arr[:] if arr.ndim == 2 else arr[step])

    def annotation_versions(self) -> list[int]:
        """The episode's annotation versions (groups ``annotation_v<n>``), ascending; empty if none."""
        found = (_ANNOTATION_NAME.match(name) for name in self._group.group_keys())
        return sorted(int(m.group(1)) for m in found if m)

    @property
    def annotation_version(self) -> int | None:
        """The newest annotation version, the one ``modes``/``segments``/``keyposes`` read; ``None`` if none."""
        versions = self.annotation_versions()
        return versions[-1] if versions else None

    def annotation_attrs(self, version: int | None = None) -> dict[str, Any]:
        """The attrs of annotation ``version`` (default the newest); ``KeyError`` if there is none."""
        version = self.annotation_version if version is None else version
        if version is None:
            raise KeyError(f"episode {self.name} has no annotation version")
        return self.group_attrs(annotation_group(version))

    def _labels_prefix(self) -> str | None:
        version = self.annotation_version
        return None if version is None else annotation_group(version)

    def keyposes(self) -> dict[str, np.ndarray]:
        """The keypose table as numpy arrays (K rows; K may be 0), ``kind`` included (0 arm, 1 base).

        Read from the newest annotation version if the episode has one, else from the recording
        (``keyposes/``, whose segments are all ``arm``)."""
        prefix = self._labels_prefix()
        if prefix is not None:
            return {name: np.asarray(self[f"{prefix}/{name}"][:]) for name in ANNOTATION_KEYPOSE_FIELDS}
        table = {name: np.asarray(self[f"keyposes/{name}"][:]) for name in _KEYPOSE_FIELDS}
        table["kind"] = np.zeros(table["start_step"].shape[0], dtype=np.int8)
        return table

    def modes(self) -> np.ndarray:
        """(T,) int8 mode per step, its ``PolicyMode.label``: the newest annotation's, else ``action/mode``."""
        prefix = self._labels_prefix()
        return np.asarray(self["action/mode" if prefix is None else f"{prefix}/mode"][:])

    def segments(self) -> np.ndarray:
        """(T,) int32 segment index per step: the newest annotation's, else ``action/segment``."""
        prefix = self._labels_prefix()
        return np.asarray(self["action/segment" if prefix is None else f"{prefix}/segment"][:])

    def needs_annotation(self) -> bool:
        """Whether the recording says it was never annotated (``annotated: False``, e.g. teleoperation)
        and no annotation version was added since."""
        return self.attrs.get("annotated", True) is False and self.annotation_version is None

    def control(self) -> ControlForm:
        """How the episode's actions moved the robot (attr ``control``; ``whole_body`` where absent).
        A ``base_arm`` episode has ``action/base_target`` and ``action/ee_target_base``."""
        return ControlForm.parse(self.attrs.get("control", ControlForm.WHOLE_BODY.value), f"{self.name}'s control")


def episodes_control(episodes: Iterable[Episode]) -> ControlForm:
    """The one control form of ``episodes`` (a policy learns one action space); ``DatasetError``
    naming the mix where they differ."""
    forms = {episode.name: episode.control() for episode in episodes}
    distinct = sorted(set(forms.values()))
    if len(distinct) > 1:
        examples = ", ".join(f"{next(n for n, f in forms.items() if f is form)} is {form}" for form in distinct)
        raise DatasetError(f"the episodes mix control forms ({examples}); train on one form at a time")
    return distinct[0] if distinct else ControlForm.WHOLE_BODY


class Dataset:
    """A read-only view of a HoMeR dataset: the complete episodes listed when it was opened."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        attrs = _read_root_attrs(self.path)
        self.meta = DatasetMeta.from_attrs(attrs)
        self.episodes: list[str] = list(attrs["episodes"])
        self._root = zarr.open_group(LocalStore(self.path, read_only=True), mode="r")

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, index: int | str) -> Episode:
        """Episode by position in ``episodes`` (negative counts from the end) or by name."""
        if isinstance(index, str):
            if index not in self.episodes:
                raise KeyError(f"dataset {self.path} has no complete episode {index!r}")
            name = index
        else:
            if not -len(self.episodes) <= index < len(self.episodes):
                raise IndexError(f"episode {index} out of range: dataset {self.path} has {len(self.episodes)} episodes")
            name = self.episodes[index]
        return Episode(self._root[f"{EPISODES_GROUP}/{name}"], name, self.meta)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self.episodes)):
            yield self.episode(i)


def open_dataset(path: str | os.PathLike[str]) -> Dataset:
    """Open a dataset for reading; raises ``FileNotFoundError``, ``DatasetError`` or ``FormatVersionError``."""
    return Dataset(path)


# --------------------------------------------------------------------------- writing

CORE_GROUPS = frozenset({"rgb", "depth", "intrinsics", "world_from_camera", "action", "keyposes"})
"""Groups every episode has from recording; annotations may not replace them."""

_KEYPOSE_FIELDS = ("start_step", "end_step", "target_pose_world", "gripper", "salient_point_world")

ANNOTATION_PREFIX = "annotation_v"
"""An annotation version is the episode group ``annotation_v<n>`` (n = 1, 2, ...), see SCHEMA.md."""
_ANNOTATION_NAME = re.compile(rf"^{ANNOTATION_PREFIX}([1-9][0-9]*)$")
ANNOTATION_KEYPOSE_FIELDS = (*_KEYPOSE_FIELDS, "kind")
KEYPOSE_KINDS = ("arm", "base")
"""A keypose segment's ``kind`` label is its index here: which part of the robot the segment moves."""


def annotation_group(version: int) -> str:
    """The episode group name of annotation ``version`` (>= 1)."""
    if version < 1:
        raise DatasetError(f"annotation versions start at 1, got {version}")
    return f"{ANNOTATION_PREFIX}{version}"


def _vector(value: Any, shape: tuple[int, ...], what: str, dtype: type = np.float64) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.shape != shape:
        raise DatasetError(f"{what} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{what} has non-finite values")
    return arr


def _scalar(value: Any, what: str, low: float | None = None, high: float | None = None) -> float:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size != 1:
        raise DatasetError(f"{what} must be a scalar, got shape {arr.shape}")
    x = float(arr.reshape(()))
    if not np.isfinite(x):
        raise DatasetError(f"{what} is not finite")
    if (low is not None and x < low) or (high is not None and x > high):
        raise DatasetError(f"{what} must be in [{low}, {high}], got {x}")
    return x


def _get(mapping: Mapping[str, Any], key: str, what: str) -> Any:
    try:
        return mapping[key]
    except KeyError:
        raise DatasetError(f"{what} is missing {key!r}") from None


class EpisodeRecorder:
    """Collects one episode's steps and keyposes; made by ``DatasetWriter.episode``."""

    def __init__(self, writer: DatasetWriter, task: str, seed: int, attrs: Mapping[str, Any] | None) -> None:
        self._writer = writer
        meta = writer.meta
        user = _jsonable(dict(attrs or {}), "episode attrs")
        clash = RESERVED_EPISODE_ATTRS.intersection(user)
        if clash:
            raise DatasetError(f"episode attrs may not use the reserved names {sorted(clash)}")
        if not isinstance(task, str) or not task:
            raise DatasetError(f"task must be a non-empty string, got {task!r}")
        self._attrs: dict[str, Any] = {"task": task, "seed": int(seed), "success": None, **user}
        self._cameras = meta.cameras
        self._H, self._W = meta.image_size
        self._N = meta.num_points
        self._num_steps = 0
        # Large per-step arrays: buffered, then appended to the incomplete group every flush_every steps.
        self._big: dict[str, list[np.ndarray]] = {key: [] for key in self._big_keys()}
        # Small per-step arrays: kept in memory, written at commit.
        self._small: dict[str, list[np.ndarray]] = {key: [] for key in self._small_keys()}
        self._keyposes: list[tuple[int, int, np.ndarray, float, np.ndarray]] = []

        episodes_dir = writer.path / EPISODES_GROUP
        self.tmp_name = f"{INCOMPLETE_PREFIX}{uuid.uuid4().hex}"
        self._tmp_dir = episodes_dir / self.tmp_name
        # Created under the dataset lock so that no clean-up sees the directory before its owner lock.
        with _locked(writer._lock_path):
            self._group = zarr.open_group(LocalStore(writer.path), path=f"{EPISODES_GROUP}/{self.tmp_name}", mode="w-")
            # Held for the episode's lifetime; a dead owner releases it and its directory becomes stale.
            self._owner_fd = os.open(self._tmp_dir / _OWNER_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
            fcntl.flock(self._owner_fd, fcntl.LOCK_EX)
        self._arrays: dict[str, zarr.Array] = {}

    def _big_keys(self) -> list[str]:
        return [f"rgb/{c}" for c in self._cameras] + [f"depth/{c}" for c in self._cameras] + [ObsKey.POINT_CLOUD]

    def _small_keys(self) -> list[str]:
        return (
            [f"world_from_camera/{c}" for c in self._cameras]
            + [f"intrinsics/{c}" for c in self._cameras]
            + [ObsKey.EE_POSE_WORLD, ObsKey.EE_POSE_BASE, ObsKey.GRIPPER_OPENING, ObsKey.BASE_POSE, ObsKey.Q]
            + ["action/ee_target_world", "action/gripper", "action/mode", "action/segment"]
        )

    @property
    def num_steps(self) -> int:
        return self._num_steps

    def add_step(self, obs: Mapping[str, Any], action: Mapping[str, Any]) -> None:
        """Record the observation at step t and the action executed from it (see SCHEMA.md)."""
        t = self._num_steps
        where = f"step {t}"
        big: dict[str, np.ndarray] = {}
        small: dict[str, np.ndarray] = {}
        rgb = _get(obs, ObsKey.RGB, f"obs at {where}")
        depth = _get(obs, ObsKey.DEPTH, f"obs at {where}")
        intr = _get(obs, ObsKey.INTRINSICS, f"obs at {where}")
        wfc = _get(obs, ObsKey.WORLD_FROM_CAMERA, f"obs at {where}")
        for cam in self._cameras:
            image = np.asarray(_get(rgb, cam, f"obs['rgb'] at {where}"))
            if image.dtype != np.uint8 or image.shape != (self._H, self._W, 3):
                raise DatasetError(
                    f"obs['rgb'][{cam!r}] at {where} must be uint8 {(self._H, self._W, 3)}, got {image.dtype} {image.shape}"
                )
            d = np.asarray(_get(depth, cam, f"obs['depth'] at {where}"), dtype=np.float32)
            if d.shape != (self._H, self._W):
                raise DatasetError(f"obs['depth'][{cam!r}] at {where} must be {(self._H, self._W)}, got {d.shape}")
            big[f"rgb/{cam}"] = image
            big[f"depth/{cam}"] = d
            small[f"intrinsics/{cam}"] = _vector(
                _get(intr, cam, f"obs['intrinsics'] at {where}"), (3, 3), f"obs['intrinsics'][{cam!r}] at {where}"
            )
            small[f"world_from_camera/{cam}"] = _vector(
                _get(wfc, cam, f"obs['world_from_camera'] at {where}"),
                (4, 4),
                f"obs['world_from_camera'][{cam!r}] at {where}",
            )
        big[ObsKey.POINT_CLOUD] = _vector(
            _get(obs, ObsKey.POINT_CLOUD, f"obs at {where}"), (self._N, 6), f"obs['point_cloud'] at {where}", np.float32
        )
        poses = ((ObsKey.EE_POSE_WORLD, (7,)), (ObsKey.EE_POSE_BASE, (7,)), (ObsKey.BASE_POSE, (3,)), (ObsKey.Q, (10,)))
        for key, shape in poses:
            small[key] = _vector(_get(obs, key, f"obs at {where}"), shape, f"obs[{key!r}] at {where}")
        small[ObsKey.GRIPPER_OPENING] = np.float64(
            _scalar(_get(obs, ObsKey.GRIPPER_OPENING, f"obs at {where}"), f"obs['gripper_opening'] at {where}")
        )

        small["action/ee_target_world"] = _vector(
            _get(action, "ee_target_world", f"action at {where}"), (7,), f"action['ee_target_world'] at {where}"
        )
        small["action/gripper"] = np.float64(
            _scalar(_get(action, "gripper", f"action at {where}"), f"action['gripper'] at {where}", 0.0, 1.0)
        )
        mode = _get(action, "mode", f"action at {where}")
        if not isinstance(mode, str) or mode not in POLICY_MODE_NAMES:
            raise DatasetError(f"action['mode'] at {where} must be one of {list(POLICY_MODE_NAMES)}, got {mode!r}")
        small["action/mode"] = np.int8(PolicyMode(mode).label)
        segment = _get(action, "segment", f"action at {where}")
        if isinstance(segment, bool) or not isinstance(segment, (int, np.integer)) or segment < 0:
            raise DatasetError(f"action['segment'] at {where} must be a non-negative int, got {segment!r}")
        small["action/segment"] = np.int32(segment)
        decoupled = DECOUPLED_ACTION_KEYS.intersection(action)
        if decoupled and decoupled != DECOUPLED_ACTION_KEYS:
            raise DatasetError(
                f"action at {where} has {sorted(decoupled)} but a decoupled action has both of {sorted(DECOUPLED_ACTION_KEYS)}"
            )
        if t > 0 and bool(decoupled) != ("action/base_target" in self._small):
            raise DatasetError(
                f"action at {where}: an episode's steps are all decoupled (base_target, ee_target_base) or none"
            )
        if decoupled:
            small["action/base_target"] = _vector(action["base_target"], (3,), f"action['base_target'] at {where}")
            small["action/ee_target_base"] = _vector(
                action["ee_target_base"], (7,), f"action['ee_target_base'] at {where}"
            )

        for key, value in big.items():
            self._big[key].append(value)
        for key, value in small.items():
            self._small.setdefault(key, []).append(value)
        self._num_steps += 1
        if len(self._big[ObsKey.POINT_CLOUD]) >= self._writer.flush_every:
            self._flush()

    def add_keypose(
        self,
        start_step: int,
        end_step: int,
        target_pose_world: Any,
        gripper: float,
        salient_point_world: Any,
    ) -> None:
        """One keypose segment: steps ``[start_step, end_step)`` move to ``target_pose_world`` (7,)."""
        start, end = int(start_step), int(end_step)
        if not 0 <= start < end:
            raise DatasetError(f"keypose segment needs 0 <= start_step < end_step, got [{start}, {end})")
        pose = _vector(target_pose_world, (7,), "keypose target_pose_world")
        if np.linalg.norm(pose[3:]) < 1e-9:
            raise DatasetError("keypose target_pose_world has a zero quaternion")
        self._keyposes.append(
            (
                start,
                end,
                pose,
                _scalar(gripper, "keypose gripper", 0.0, 1.0),
                _vector(salient_point_world, (3,), "keypose salient_point_world"),
            )
        )

    def set_success(self, success: bool) -> None:
        self._attrs["success"] = bool(success)

    def _flush(self) -> None:
        for key, frames in self._big.items():
            if not frames:
                continue
            block = np.stack(frames)
            arr = self._arrays.get(key)
            if arr is None:
                arr = self._group.create_array(
                    key, shape=(0, *block.shape[1:]), chunks=(1, *block.shape[1:]), dtype=block.dtype
                )
                self._arrays[key] = arr
            arr.append(block, axis=0)
            frames.clear()

    def _commit(self) -> str:
        """Write everything, rename the episode into place, list it; returns its name."""
        if self._num_steps == 0:
            raise DatasetError("an episode needs at least one step; nothing was recorded")
        T = self._num_steps
        for start, end, *_ in self._keyposes:
            if end > T:
                raise DatasetError(f"keypose segment [{start}, {end}) ends after the episode's {T} steps")
        self._flush()
        for key, values in self._small.items():
            data = np.stack(values)
            if key.startswith("intrinsics/") and np.all(data == data[0]):
                data = data[0]  # constant intrinsics are stored once, (3, 3)
            self._group.create_array(key, data=data)
        K = len(self._keyposes)
        table = {
            "start_step": np.array([k[0] for k in self._keyposes], dtype=np.int64),
            "end_step": np.array([k[1] for k in self._keyposes], dtype=np.int64),
            "target_pose_world": np.array([k[2] for k in self._keyposes], dtype=np.float64).reshape(K, 7),
            "gripper": np.array([k[3] for k in self._keyposes], dtype=np.float64),
            "salient_point_world": np.array([k[4] for k in self._keyposes], dtype=np.float64).reshape(K, 3),
        }
        for name in _KEYPOSE_FIELDS:
            data = table[name]
            if K == 0:  # zarr needs a non-empty chunk shape
                self._group.create_array(
                    f"keyposes/{name}", shape=data.shape, chunks=(1, *data.shape[1:]), dtype=data.dtype
                )
            else:
                self._group.create_array(f"keyposes/{name}", data=data)
        self._group.attrs.update({**self._attrs, "num_steps": T, "num_keyposes": K})
        return self._writer._publish(self)

    def _release(self) -> None:
        if self._owner_fd >= 0:
            os.close(self._owner_fd)
            self._owner_fd = -1

    def _discard(self) -> None:
        self._release()
        shutil.rmtree(self._tmp_dir, ignore_errors=True)


def write_annotation(
    path: str | os.PathLike[str],
    episode: str,
    group: str,
    arrays: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> None:
    """Add the group ``group`` (its ``arrays`` and ``attrs``) to the complete episode ``episode``.

    Annotations are computed from a dataset after recording (``homer keypoints annotate``). The
    group is written in full under ``episodes/.incomplete-<uuid>/`` (holding an owner lock, like
    an episode being recorded) and renamed into the episode (``os.rename``, atomic) under the
    dataset lock, so a reader sees no group or a complete one, never a part. An existing group of
    that name is refused unless ``overwrite``. Replacing one takes two renames, the old group out
    of the way and the new one in: between them (microseconds) a reader sees none, an error in
    the second puts the old one back, and a process killed exactly there leaves the episode
    without the group (it is derived data: annotate again). Directories left by killed
    annotators or writers are removed by the next ``write_annotation`` or ``DatasetWriter``.
    """
    root = Path(path)
    listed = _read_root_attrs(root)["episodes"]
    if episode not in listed:
        raise DatasetError(f"dataset {root} has no complete episode {episode!r}")
    if not re.fullmatch(r"[a-z][a-z0-9_]*", group) or group in CORE_GROUPS:
        raise DatasetError(
            f"annotation group must be a lower-case name other than {sorted(CORE_GROUPS)}, got {group!r}"
        )
    episodes_dir = root / EPISODES_GROUP
    final = episodes_dir / episode / group

    def refuse_existing() -> None:
        if final.exists() and not overwrite:
            raise DatasetError(f"episode {episode} already has a {group!r} group (pass overwrite=True to replace it)")

    refuse_existing()
    tmp_name = f"{INCOMPLETE_PREFIX}{uuid.uuid4().hex}"
    tmp_dir = episodes_dir / tmp_name
    with _locked(root / LOCK_FILE):
        _clean_up_store(root)
        tmp = zarr.open_group(LocalStore(root), path=f"{EPISODES_GROUP}/{tmp_name}", mode="w-")
        owner_fd = os.open(tmp_dir / _OWNER_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:  # locked before the dataset lock is released, so that no clean-up takes it for stale
            fcntl.flock(owner_fd, fcntl.LOCK_EX)
        except BaseException:
            os.close(owner_fd)
            shutil.rmtree(tmp_dir, ignore_errors=True)
            raise
    try:
        for key, values in arrays.items():
            data = np.asarray(values)
            if data.size == 0:  # zarr needs a non-empty chunk shape
                tmp.create_array(key, shape=data.shape, chunks=(1, *data.shape[1:]), dtype=data.dtype)
            else:
                tmp.create_array(key, data=data)
        tmp.attrs.update(_jsonable(dict(attrs or {}), f"{group} attrs"))
        old: Path | None = None
        with _locked(root / LOCK_FILE):
            refuse_existing()  # again: another annotator may have written it meanwhile
            (tmp_dir / _OWNER_LOCK).unlink()
            if final.exists():
                old = episodes_dir / f"{INCOMPLETE_PREFIX}{uuid.uuid4().hex}"
                os.rename(final, old)
            try:
                os.rename(tmp_dir, final)
            except BaseException:
                if old is not None:
                    os.rename(old, final)
                raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp_dir, ignore_errors=True)
        raise
    finally:
        os.close(owner_fd)


def write_annotation_version(
    path: str | os.PathLike[str],
    episode: str,
    mode: np.ndarray,
    segment: np.ndarray,
    keyposes: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    created_by: str = "homer annotate",
) -> int:
    """Write the episode's next annotation version ``annotation_v<n+1>`` (with ``write_annotation``,
    atomic); returns ``n + 1``. The recording and older versions stay as they are.

    ``mode`` (T,) labels 0 keypose, 1 dense, 2 terminate; ``segment`` (T,) indices; ``keyposes``
    the table of ``ANNOTATION_KEYPOSE_FIELDS`` (K rows), each row a keypose segment
    ``[start_step, end_step)`` whose steps are all keypose, ``salient_point_world`` NaN where not
    yet given. ``attrs`` (e.g. per-keypose done flags) are stored beside ``created_by``,
    ``created`` (UTC, ISO 8601) and ``based_on`` (the version it replaces, 0 for the recording).
    """
    dataset = Dataset(path)
    ep = dataset.episode(episode)
    T = ep.num_steps
    mode = np.asarray(mode)
    segment = np.asarray(segment)
    if mode.shape != (T,) or not np.isin(mode, (0, 1, 2)).all():
        raise DatasetError(f"episode {episode}: mode must be ({T},) labels in {{0, 1, 2}}, got shape {mode.shape}")
    if segment.shape != (T,) or (segment < 0).any():
        raise DatasetError(f"episode {episode}: segment must be ({T},) non-negative indices, got shape {segment.shape}")
    missing = [name for name in ANNOTATION_KEYPOSE_FIELDS if name not in keyposes]
    if missing:
        raise DatasetError(f"episode {episode}: the keypose table is missing {missing}")
    K = np.asarray(keyposes["start_step"]).shape[0]
    shapes = {"start_step": (K,), "end_step": (K,), "target_pose_world": (K, 7), "gripper": (K,)}
    table: dict[str, np.ndarray] = {
        "start_step": np.asarray(keyposes["start_step"], dtype=np.int64),
        "end_step": np.asarray(keyposes["end_step"], dtype=np.int64),
        "target_pose_world": np.asarray(keyposes["target_pose_world"], dtype=np.float64).reshape(-1, 7),
        "gripper": np.asarray(keyposes["gripper"], dtype=np.float64),
        "salient_point_world": np.asarray(keyposes["salient_point_world"], dtype=np.float64).reshape(-1, 3),
        "kind": np.asarray(keyposes["kind"], dtype=np.int8),
    }
    for name, shape in {**shapes, "salient_point_world": (K, 3), "kind": (K,)}.items():
        if table[name].shape != shape:
            raise DatasetError(f"episode {episode}: keyposes {name} must have shape {shape}, got {table[name].shape}")
    for k in range(K):
        start, end = int(table["start_step"][k]), int(table["end_step"][k])
        what = f"episode {episode}: keypose {k} [{start}, {end})"
        if not 0 <= start < end <= T or (mode[start:end] != 0).any():
            raise DatasetError(f"{what} must lie in [0, {T}) on keypose steps only")
        if (
            not np.isfinite(table["target_pose_world"][k]).all()
            or np.linalg.norm(table["target_pose_world"][k, 3:]) < 1e-9
        ):
            raise DatasetError(f"{what} needs a finite target pose with a non-zero quaternion")
        _scalar(table["gripper"][k], f"{what} gripper", 0.0, 1.0)
        if not 0 <= table["kind"][k] < len(KEYPOSE_KINDS):
            raise DatasetError(f"{what} kind must be one of {list(range(len(KEYPOSE_KINDS)))} {KEYPOSE_KINDS}")
    version = (ep.annotation_version or 0) + 1
    arrays = {"mode": mode.astype(np.int8), "segment": segment.astype(np.int32), **table}
    meta = {
        **dict(attrs or {}),
        "created_by": created_by,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "based_on": version - 1,
    }
    write_annotation(path, episode, annotation_group(version), arrays, meta)
    return version


def _clean_up_store(path: Path) -> None:
    """Remove directories of dead writers and annotators, and unlisted ``ep_*`` directories.

    The caller holds the dataset lock."""
    listed = set(_read_root_attrs(path)["episodes"])
    episodes_dir = path / EPISODES_GROUP
    for entry in episodes_dir.iterdir():
        if entry.name.startswith(INCOMPLETE_PREFIX):
            owner = entry / _OWNER_LOCK
            if owner.exists():
                with _locked(owner, blocking=False) as free:
                    if not free:
                        continue  # a live writer is still recording it
            shutil.rmtree(entry, ignore_errors=True)
        elif _EPISODE_NAME.match(entry.name) and entry.name not in listed:
            shutil.rmtree(entry, ignore_errors=True)
    for partial in path.glob("*.partial"):  # zarr's temporary files from a killed attrs write
        partial.unlink(missing_ok=True)


class DatasetWriter:
    """Creates a dataset at ``path``, or opens an existing one to append episodes.

    Appending checks that ``cameras``, ``image_size``, ``control_hz`` and ``num_points`` match the
    store and that it has this code's ``FORMAT_VERSION``; ``metadata`` keys already in the store
    must keep their values (new keys are added). Opening cleans up episodes left by dead writers.
    Commits hold the store's lock, so several collection processes may append to one dataset.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        cameras: Sequence[str] = ("base1", "base2", "wrist"),
        image_size: tuple[int, int] = (128, 128),
        control_hz: float = 10.0,
        num_points: int = 1024,
        metadata: Mapping[str, Any] | None = None,
        flush_every: int = 32,
    ) -> None:
        self.path = Path(path)
        cameras = tuple(cameras)
        if (
            not cameras
            or len(set(cameras)) != len(cameras)
            or not all(isinstance(c, str) and re.fullmatch(r"[A-Za-z0-9_]+", c) for c in cameras)
        ):
            raise DatasetError(f"cameras must be distinct non-empty names of [A-Za-z0-9_], got {cameras}")
        H, W = (int(v) for v in image_size)
        if H <= 0 or W <= 0:
            raise DatasetError(f"image_size must be positive (H, W), got {image_size}")
        if not control_hz > 0 or int(num_points) <= 0 or int(flush_every) <= 0:
            raise DatasetError("control_hz, num_points and flush_every must be positive")
        self.flush_every = int(flush_every)
        requested = DatasetMeta(
            format_version=FORMAT_VERSION,
            cameras=cameras,
            image_size=(H, W),
            control_hz=float(control_hz),
            num_points=int(num_points),
            created_by=CREATED_BY,
            metadata=_jsonable(dict(metadata or {}), "dataset metadata"),
        )
        if self.path.exists() and not self.path.is_dir():
            raise DatasetError(f"{self.path} exists and is not a directory")
        self.path.mkdir(parents=True, exist_ok=True)
        with _locked(self._lock_path):
            if not (self.path / "zarr.json").exists():
                if any(p.name != LOCK_FILE for p in self.path.iterdir()):
                    raise DatasetError(f"{self.path} is a non-empty directory that is not a HoMeR dataset")
                root = zarr.create_group(LocalStore(self.path), attributes={**requested.to_attrs(), "episodes": []})
                root.create_group(EPISODES_GROUP)
                self.meta = requested
            else:
                self.meta = self._check_existing(requested)
            _clean_up_store(self.path)
        self._open: EpisodeRecorder | None = None

    @property
    def _lock_path(self) -> Path:
        return self.path / LOCK_FILE

    def _check_existing(self, requested: DatasetMeta) -> DatasetMeta:
        attrs = _read_root_attrs(self.path)
        existing = DatasetMeta.from_attrs(attrs)
        for name in ("cameras", "image_size", "control_hz", "num_points"):
            have, want = getattr(existing, name), getattr(requested, name)
            if have != want:
                raise DatasetError(
                    f"dataset at {self.path} has {name}={have}, refusing to append episodes with {name}={want}"
                )
        conflicts = {k for k, v in requested.metadata.items() if k in existing.metadata and existing.metadata[k] != v}
        if conflicts:
            raise DatasetError(f"dataset at {self.path} already has different metadata for {sorted(conflicts)}")
        merged = {**existing.metadata, **requested.metadata}
        if merged != existing.metadata:
            root = zarr.open_group(LocalStore(self.path), mode="r+")
            root.attrs.update({"metadata": merged})
        return DatasetMeta(**{**existing.__dict__, "metadata": merged})

    @contextlib.contextmanager
    def episode(self, task: str, seed: int, attrs: Mapping[str, Any] | None = None) -> Iterator[EpisodeRecorder]:
        """Record one episode; leaving the block commits it, an exception discards it (and propagates)."""
        if self._open is not None:
            raise DatasetError("this writer is already recording an episode; finish it first")
        recorder = EpisodeRecorder(self, task, seed, attrs)
        self._open = recorder
        try:
            yield recorder
            recorder._commit()
        except BaseException:
            recorder._discard()
            raise
        finally:
            self._open = None

    def _publish(self, recorder: EpisodeRecorder) -> str:
        """Rename the recorder's directory to the next ``ep_<index>`` and list it (under the dataset lock)."""
        episodes_dir = self.path / EPISODES_GROUP
        with _locked(self._lock_path):
            listed: list[str] = list(_read_root_attrs(self.path)["episodes"])
            taken = [int(m.group(1)) for n in listed + os.listdir(episodes_dir) if (m := _EPISODE_NAME.match(n))]
            name = f"ep_{max(taken, default=-1) + 1:06d}"
            (recorder._tmp_dir / _OWNER_LOCK).unlink()
            recorder._release()
            os.rename(recorder._tmp_dir, episodes_dir / name)
            root = zarr.open_group(LocalStore(self.path), mode="r+")
            root.attrs.update({"episodes": [*listed, name]})
        return name

    def dataset(self) -> Dataset:
        """A fresh read view of the store (includes the episodes committed so far)."""
        return Dataset(self.path)
