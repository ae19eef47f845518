"""An episode's labels as a person edits them: consecutive segments covering steps ``[0, T)``.

A segment is a run of steps ``[start, end)`` of one mode (keypose, dense, terminate); a keypose
segment also has a kind (arm or base), a salient point (world, m; NaN until given) and a done
flag (a person gave or accepted the point). Editing never leaves a gap or an overlap. The
dataset's arrays (``action/mode``-like per-step labels, segment indices and the keypose table)
are made by :meth:`EpisodeLabels.arrays`; each keypose's target is the commanded end-effector pose
at its segment's last step, ``ee_target_world[end - 1]``, and its gripper the command there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from homer_policy.data.readers import DENSE, KEYPOSE, TERMINATE
from homer_policy.data.store import KEYPOSE_KINDS, DatasetError

MODE_NAMES = {"keypose": KEYPOSE, "dense": DENSE, "terminate": TERMINATE}
"""Mode name -> the label the dataset stores."""
ARM, BASE = (KEYPOSE_KINDS.index(name) for name in ("arm", "base"))

_NO_POINT = (np.nan, np.nan, np.nan)


@dataclass(frozen=True)
class Segment:
    """Steps ``[start, end)`` of one ``mode`` label; ``kind``, the point and ``done`` matter for keyposes."""

    start: int
    end: int
    mode: int
    kind: int = ARM
    salient_point_world: tuple[float, float, float] = _NO_POINT
    done: bool = False

    @property
    def is_keypose(self) -> bool:
        return self.mode == KEYPOSE

    @property
    def has_point(self) -> bool:
        return bool(np.isfinite(self.salient_point_world).all())


def _mode_label(mode: str | int) -> int:
    if isinstance(mode, str):
        if mode not in MODE_NAMES:
            raise ValueError(f"mode must be one of {list(MODE_NAMES)}, got {mode!r}")
        return MODE_NAMES[mode]
    if mode not in MODE_NAMES.values():
        raise ValueError(f"mode label must be one of {sorted(MODE_NAMES.values())}, got {mode}")
    return int(mode)


def _kind_label(kind: str | int) -> int:
    if isinstance(kind, str):
        if kind not in KEYPOSE_KINDS:
            raise ValueError(f"keypose kind must be one of {list(KEYPOSE_KINDS)}, got {kind!r}")
        return KEYPOSE_KINDS.index(kind)
    if not 0 <= kind < len(KEYPOSE_KINDS):
        raise ValueError(f"keypose kind label must be in [0, {len(KEYPOSE_KINDS)}), got {kind}")
    return int(kind)


@dataclass(frozen=True)
class EpisodeLabels:
    """The segments of one episode of ``num_steps`` steps, in order, covering ``[0, num_steps)``."""

    num_steps: int
    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        step = 0
        for segment in self.segments:
            if segment.start != step or segment.end <= segment.start:
                raise ValueError(f"segments must cover [0, {self.num_steps}) in order, got {self.segments}")
            step = segment.end
        if step != self.num_steps:
            raise ValueError(f"segments end at step {step}, the episode has {self.num_steps}")

    @property
    def keyposes(self) -> list[Segment]:
        return [s for s in self.segments if s.is_keypose]

    def keypose_positions(self) -> list[int]:
        """Positions in ``segments`` of the keypose segments, in order."""
        return [i for i, s in enumerate(self.segments) if s.is_keypose]

    def segment_at(self, step: int) -> int:
        """Position in ``segments`` of the segment holding ``step``."""
        if not 0 <= step < self.num_steps:
            raise ValueError(f"step {step} is outside the episode's [0, {self.num_steps})")
        return next(i for i, s in enumerate(self.segments) if s.start <= step < s.end)

    def mark(self, start: int, end: int, mode: str | int, kind: str | int = "arm") -> EpisodeLabels:
        """Steps ``[start, end)`` become one segment of ``mode`` (and ``kind``); segments it cuts
        keep their parts outside the range. A keypose keeps the point of the keypose segment that
        held ``start`` before, not done unless that segment started at ``start`` too."""
        start, end = int(start), int(end)
        if not 0 <= start < end <= self.num_steps:
            raise ValueError(f"range [{start}, {end}) must satisfy 0 <= start < end <= {self.num_steps}")
        label = _mode_label(mode)
        new = Segment(start, end, label, _kind_label(kind))
        before = self.segments[self.segment_at(start)]
        if label == KEYPOSE and before.is_keypose:
            new = dataclasses.replace(
                new, salient_point_world=before.salient_point_world, done=before.done and before.start == start
            )
        kept: list[Segment] = []
        for s in self.segments:
            if s.start < start:
                kept.append(dataclasses.replace(s, end=min(s.end, start)))
            if s.end > end:
                kept.append(dataclasses.replace(s, start=max(s.start, end), done=s.done and s.start >= end))
        return EpisodeLabels(self.num_steps, tuple(sorted([*kept, new], key=lambda s: s.start)))

    def split(self, step: int) -> EpisodeLabels:
        """Cut the segment holding ``step`` so that a new one of the same mode starts at ``step``."""
        i = self.segment_at(step)
        s = self.segments[i]
        if s.start == step:
            raise ValueError(f"step {step} already starts a segment")
        parts = (dataclasses.replace(s, end=step), dataclasses.replace(s, start=step, done=False))
        return EpisodeLabels(self.num_steps, (*self.segments[:i], *parts, *self.segments[i + 1 :]))

    def merge(self, position: int) -> EpisodeLabels:
        """Join segment ``position`` and the next one into one with the first one's labels."""
        if not 0 <= position < len(self.segments) - 1:
            raise ValueError(f"segment {position} has no next segment to merge with ({len(self.segments)} segments)")
        first, second = self.segments[position], self.segments[position + 1]
        joined = dataclasses.replace(first, end=second.end)
        return EpisodeLabels(self.num_steps, (*self.segments[:position], joined, *self.segments[position + 2 :]))

    def with_keypose(self, keypose: int, **changes: object) -> EpisodeLabels:
        """The labels with keypose ``keypose`` (its index among the keyposes) changed."""
        positions = self.keypose_positions()
        if not 0 <= keypose < len(positions):
            raise ValueError(f"keypose {keypose} out of range: the episode has {len(positions)} keyposes")
        i = positions[keypose]
        segments = list(self.segments)
        segments[i] = dataclasses.replace(segments[i], **changes)
        return EpisodeLabels(self.num_steps, tuple(segments))

    def arrays(self, ee_target_world: np.ndarray, gripper_command: np.ndarray) -> dict[str, np.ndarray]:
        """``mode`` (T,) int8, ``segment`` (T,) int32 and the keypose table (``write_annotation_version``'s)."""
        mode = np.empty(self.num_steps, dtype=np.int8)
        segment = np.empty(self.num_steps, dtype=np.int32)
        for i, s in enumerate(self.segments):
            mode[s.start : s.end] = s.mode
            segment[s.start : s.end] = i
        keyposes = self.keyposes
        last = np.array([s.end - 1 for s in keyposes], dtype=np.int64)
        return {
            "mode": mode,
            "segment": segment,
            "start_step": np.array([s.start for s in keyposes], dtype=np.int64),
            "end_step": last + 1,
            "target_pose_world": np.asarray(ee_target_world, dtype=np.float64)[last].reshape(-1, 7),
            "gripper": np.clip(np.asarray(gripper_command, dtype=np.float64)[last], 0.0, 1.0),
            "salient_point_world": np.array([s.salient_point_world for s in keyposes], dtype=np.float64).reshape(-1, 3),
            "kind": np.array([s.kind for s in keyposes], dtype=np.int8),
        }

    @classmethod
    def from_arrays(
        cls, mode: np.ndarray, segment: np.ndarray, keyposes: Mapping[str, np.ndarray], done: Sequence[bool] = ()
    ) -> EpisodeLabels:
        """The labels of a recording or an annotation version: a segment per run of equal
        (``segment``, ``mode``); a keypose run takes the point and kind of the keypose row that
        starts where it does (NaN and arm if none), and ``done[k]`` of that row."""
        mode, segment = np.asarray(mode), np.asarray(segment)
        T = mode.shape[0]
        if T == 0 or segment.shape != mode.shape:
            raise DatasetError(
                f"mode and segment must be equal non-empty (T,) arrays, got {mode.shape}, {segment.shape}"
            )
        rows = {int(s): k for k, s in enumerate(np.asarray(keyposes["start_step"]))}
        cuts = [0, *(np.flatnonzero((np.diff(mode) != 0) | (np.diff(segment) != 0)) + 1).tolist(), T]
        segments = []
        for start, end in zip(cuts[:-1], cuts[1:], strict=True):
            label = int(mode[start])
            k = rows.get(start) if label == KEYPOSE else None
            if k is None:
                segments.append(Segment(start, end, label))
                continue
            point = tuple(float(v) for v in np.asarray(keyposes["salient_point_world"][k]))
            kind = int(keyposes["kind"][k]) if "kind" in keyposes else ARM
            segments.append(Segment(start, end, label, kind, point, bool(done[k]) if k < len(done) else False))
        return cls(T, tuple(segments))
