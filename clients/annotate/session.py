"""The annotation tool's state and actions, without a GUI: what the browser wires up and tests drive.

An :class:`AnnotationSession` holds every episode's labels (the newest annotation version, else
the recording's labels or the default segments, ``defaults.initial_labels``), the episode and
frame on screen, a step range ``[start, end)`` to mark and the selected keypose. ``save`` writes
the episode's labels as its next annotation version, with per-keypose ``done`` flags and
``complete`` (every keypose done) in its attrs, so opening the dataset again resumes at the
first episode not complete.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from homer.clients.annotate.defaults import SegmentationConfig, initial_labels
from homer.clients.annotate.picking import nearest_point_to_ray, project_to_pixel
from homer.clients.annotate.render import draw_marker, enlarge, timeline_image
from homer.clients.annotate.timeline import EpisodeLabels, Segment
from homer_client.vocabulary import ObsKey

from homer_policy.data.store import DatasetError, Episode, open_dataset, write_annotation_version


@dataclass(frozen=True)
class Progress:
    """How much is left: episodes whose newest version is not complete, keyposes not done."""

    episodes: int
    episodes_left: int
    keyposes: int
    keyposes_left: int

    def text(self) -> str:
        return (
            f"{self.episodes_left} of {self.episodes} episodes left, "
            f"{self.keyposes_left} of {self.keyposes} keyposes left"
        )


def saved_labels(episode: Episode) -> tuple[EpisodeLabels, bool] | None:
    """The newest annotation version's labels and whether it was saved complete; ``None`` if none."""
    if episode.annotation_version is None:
        return None
    attrs = episode.annotation_attrs()
    labels = EpisodeLabels.from_arrays(episode.modes(), episode.segments(), episode.keyposes(), attrs.get("done", ()))
    return labels, bool(attrs.get("complete", False))


class AnnotationSession:
    """Annotate the dataset at ``path``: select, scrub, mark, click, save (module doc)."""

    def __init__(self, path: str | os.PathLike[str], segmentation: SegmentationConfig | None = None) -> None:
        self.path = Path(path)
        self.dataset = open_dataset(self.path)
        if len(self.dataset) == 0:
            raise DatasetError(f"dataset {self.path} has no complete episode to annotate")
        self._labels: dict[str, EpisodeLabels] = {}
        self._complete: dict[str, bool] = {}
        for episode in self.dataset:
            saved = saved_labels(episode)
            self._labels[episode.name], self._complete[episode.name] = (
                saved if saved is not None else (initial_labels(episode, segmentation or SegmentationConfig()), False)
            )
        self.unsaved: set[str] = set()
        left = [i for i, name in enumerate(self.dataset.episodes) if not self._complete[name]]
        self.select_episode(left[0] if left else 0)

    # ------------------------------------------------------------------ what is on screen

    @property
    def labels(self) -> EpisodeLabels:
        """The labels of the episode on screen."""
        return self._labels[self.episode.name]

    @property
    def keyposes(self) -> list[Segment]:
        return self.labels.keyposes

    def select_episode(self, index: int) -> None:
        """Show episode ``index`` at frame 0 with its first keypose selected (if any)."""
        self.episode = self.dataset.episode(index)
        self.episode_index = index % len(self.dataset)
        self.frame = 0
        self.range = (0, 1)
        self.keypose: int | None = 0 if self.keyposes else None

    def next_episode(self) -> None:
        """The next episode not complete after the current one (wrapping), else the next one."""
        names = self.dataset.episodes
        order = [(self.episode_index + k) % len(names) for k in range(1, len(names) + 1)]
        left = [i for i in order if not self._complete[names[i]]]
        self.select_episode(left[0] if left else order[0])

    def set_frame(self, step: int) -> None:
        if not 0 <= step < self.labels.num_steps:
            raise ValueError(f"frame {step} is outside episode {self.episode.name}'s [0, {self.labels.num_steps})")
        self.frame = int(step)

    def set_range(self, start: int, end: int) -> None:
        """The steps ``[start, end)`` the next ``mark_range`` labels."""
        if not 0 <= start < end <= self.labels.num_steps:
            raise ValueError(f"range [{start}, {end}) must satisfy 0 <= start < end <= {self.labels.num_steps}")
        self.range = (int(start), int(end))

    def range_from_frame(self) -> None:
        """The range starts at the current frame (and ends after it if it ended before)."""
        self.set_range(self.frame, max(self.range[1], self.frame + 1))

    def range_to_frame(self) -> None:
        """The range ends with the current frame (and starts at it if it started after)."""
        self.set_range(min(self.range[0], self.frame), self.frame + 1)

    # ------------------------------------------------------------------ editing

    def _edit(self, labels: EpisodeLabels) -> None:
        self._labels[self.episode.name] = labels
        self.unsaved.add(self.episode.name)
        count = len(labels.keyposes)
        if not count:
            self.keypose = None
        elif self.keypose is None or self.keypose >= count:
            self.keypose = count - 1

    def mark(self, start: int, end: int, mode: str, kind: str = "arm") -> None:
        """Steps ``[start, end)`` become one ``mode`` segment (``kind`` arm or base for a keypose)."""
        self._edit(self.labels.mark(start, end, mode, kind))
        if mode == "keypose":
            self.keypose = next(k for k, s in enumerate(self.keyposes) if s.start == start)

    def mark_range(self, mode: str, kind: str = "arm") -> None:
        self.mark(*self.range, mode, kind)

    def split(self, step: int | None = None) -> None:
        """A new segment starts at ``step`` (default the current frame)."""
        self._edit(self.labels.split(self.frame if step is None else step))

    def merge(self, step: int | None = None) -> None:
        """The segment holding ``step`` (default the current frame) absorbs the next one."""
        self._edit(self.labels.merge(self.labels.segment_at(self.frame if step is None else step)))

    def select_keypose(self, keypose: int) -> None:
        """Select keypose ``keypose`` (index among the episode's keyposes) and show its first step."""
        if not 0 <= keypose < len(self.keyposes):
            raise ValueError(f"keypose {keypose} out of range: episode {self.episode.name} has {len(self.keyposes)}")
        self.keypose = keypose
        self.frame = self.keyposes[keypose].start

    def _selected(self) -> Segment:
        if self.keypose is None:
            raise ValueError(f"episode {self.episode.name} has no keypose segment: mark one first")
        return self.keyposes[self.keypose]

    def keypose_cloud(self) -> np.ndarray:
        """(N, 6) fused cloud (xyz world m, rgb [0, 1]) at the selected keypose's first step."""
        return np.asarray(self.episode[ObsKey.POINT_CLOUD][self._selected().start], dtype=np.float64)

    def set_salient_point(self, point_world: np.ndarray) -> None:
        """The selected keypose's salient point (3,) world (m); the keypose is done."""
        point = np.asarray(point_world, dtype=np.float64).reshape(3)
        if not np.isfinite(point).all():
            raise ValueError(f"a salient point must be finite, got {point}")
        self._selected()
        self._edit(self.labels.with_keypose(self.keypose, salient_point_world=tuple(point.tolist()), done=True))

    def click_ray(self, origin_world: np.ndarray, direction_world: np.ndarray) -> np.ndarray:
        """A click in the 3D view: the keypose cloud's point nearest the ray becomes the salient point."""
        cloud = self.keypose_cloud()
        point = cloud[nearest_point_to_ray(cloud[:, :3], origin_world, direction_world), :3]
        self.set_salient_point(point)
        return point

    def accept(self) -> None:
        """Every keypose of the episode that has a salient point (e.g. a scripted one's) is done."""
        labels = self.labels
        for k, segment in enumerate(labels.keyposes):
            if segment.has_point and not segment.done:
                labels = labels.with_keypose(k, done=True)
        self._edit(labels)

    def save(self) -> int:
        """Write the episode's labels as its next annotation version; returns the version."""
        labels = self.labels
        arrays = labels.arrays(self.episode["action/ee_target_world"][:], self.episode["action/gripper"][:])
        done = [s.done and s.has_point for s in labels.keyposes]
        complete = all(done)
        version = write_annotation_version(
            self.path,
            self.episode.name,
            arrays.pop("mode"),
            arrays.pop("segment"),
            arrays,
            attrs={"done": done, "complete": complete},
        )
        self._complete[self.episode.name] = complete
        self.unsaved.discard(self.episode.name)
        return version

    # ------------------------------------------------------------------ what the GUI shows

    def progress(self) -> Progress:
        keyposes = [s for labels in self._labels.values() for s in labels.keyposes]
        return Progress(
            episodes=len(self._labels),
            episodes_left=sum(not done for done in self._complete.values()),
            keyposes=len(keyposes),
            keyposes_left=sum(not (s.done and s.has_point) for s in keyposes),
        )

    def camera_views(self, display_px: int = 256) -> dict[str, np.ndarray]:
        """Each camera's frame at the current step, enlarged, the selected salient point marked."""
        point = None if self.keypose is None else np.asarray(self.keyposes[self.keypose].salient_point_world)
        views: dict[str, np.ndarray] = {}
        for camera in self.dataset.meta.cameras:
            image, factor = enlarge(np.asarray(self.episode[f"rgb/{camera}"][self.frame]), display_px)
            if point is not None and np.isfinite(point).all():
                uv = project_to_pixel(
                    point,
                    self.episode.intrinsics(camera, self.frame),
                    self.episode[f"world_from_camera/{camera}"][self.frame],
                )
                if uv is not None:  # pixel centres: (u + 0.5) f - 0.5 in the enlarged image
                    image = draw_marker(image, ((uv[0] + 0.5) * factor - 0.5, (uv[1] + 0.5) * factor - 0.5))
            views[camera] = image
        return views

    def timeline(self, width: int = 512) -> np.ndarray:
        return timeline_image(self.labels, self.frame, self.range, width=width)
