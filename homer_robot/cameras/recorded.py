"""A recorded camera: frames replayed from a dataset episode or from a folder of PNG + .npy files.

A dataset episode (``homer_policy.data.store``) gives ``rgb/<cam>``, ``depth/<cam>``,
``intrinsics/<cam>`` and ``world_from_camera/<cam>`` per step, recorded at ``control_hz``; its
``base_from_camera`` is ``P(base_pose)^-1 @ world_from_camera`` (``homer_robot.frames``: the base
frame on the floor under the base centre, x forward, z up). A folder holds ``rgb_NNNNNN.png``, optional
``depth_NNNNNN.npy`` (float32 metres) and ``camera.json`` (``write_frame_folder`` writes it).
``realtime=True`` replays at the recorded times (a read returns the newest frame due, as a live
camera would, so a frame may come twice); otherwise each read returns the next frame, stamped with
the time of the read. Past the end, ``RecordingEnded``.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from homer_policy.data.store import open_dataset
from homer_robot.cameras.base import CameraError, CameraFrame, as_intrinsics, as_transform
from homer_robot.frames import planar_pose_to_matrix

FOLDER_META = "camera.json"
_RGB_NAME = re.compile(r"rgb_(\d{6})\.png")


class RecordingEnded(CameraError):
    """Every recorded frame has been read."""


class RecordedCamera:
    """Replays a list of frames; build one with ``from_dataset`` or ``from_folder``."""

    def __init__(self, name: str, frames: Sequence[CameraFrame], recorded_times_s: Sequence[float], realtime: bool):
        if len(frames) == 0:
            raise CameraError(f"recorded camera {name!r} has no frames")
        if len(recorded_times_s) != len(frames) or np.any(np.diff(recorded_times_s) <= 0):
            raise CameraError(f"recorded camera {name!r}: need one strictly increasing time per frame")
        self.name = name
        self._frames = list(frames)
        self._times_s = np.asarray(recorded_times_s, dtype=np.float64) - float(recorded_times_s[0])
        self.realtime = realtime
        self._next = 0
        self._start_s: float | None = None
        self._last_stamp = -np.inf
        self._period_s = float(np.mean(np.diff(self._times_s))) if len(frames) > 1 else 1.0 / 30.0

    def __len__(self) -> int:
        return len(self._frames)

    @classmethod
    def from_dataset(cls, path: str | Path, camera: str, episode: int | str = 0, realtime: bool = False):
        """Camera ``camera`` of one episode of a HoMeR dataset."""
        dataset = open_dataset(path)
        if camera not in dataset.meta.cameras:
            raise CameraError(f"dataset {path} has no camera {camera!r}; it has {list(dataset.meta.cameras)}")
        ep = dataset.episode(episode)
        rgb, depth = ep[f"rgb/{camera}"][:], ep.get(f"depth/{camera}")
        depth = None if depth is None else depth[:]
        world_from_camera, base_pose = ep[f"world_from_camera/{camera}"][:], ep["base_pose"][:]
        frames = []
        for t in range(ep.num_steps):
            base_from_camera = np.linalg.inv(planar_pose_to_matrix(base_pose[t])) @ world_from_camera[t]
            frames.append(
                CameraFrame(
                    camera,
                    np.asarray(rgb[t]),
                    None if depth is None else np.asarray(depth[t], dtype=np.float32),
                    ep.intrinsics(camera, t),
                    0.0,
                    t,
                    base_from_camera,
                    world_from_camera[t],
                )
            )
        return cls(camera, frames, np.arange(ep.num_steps) / dataset.meta.control_hz, realtime)

    @classmethod
    def from_folder(cls, folder: str | Path, realtime: bool = False):
        """The frames of a folder written by ``write_frame_folder`` (or by hand, in its layout)."""
        folder = Path(folder)
        meta_path = folder / FOLDER_META
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise CameraError(f"recorded camera folder {folder}: cannot read {FOLDER_META}: {error}") from None
        indices = sorted(int(m.group(1)) for p in folder.iterdir() if (m := _RGB_NAME.fullmatch(p.name)))
        if not indices:
            raise CameraError(f"recorded camera folder {folder} has no rgb_NNNNNN.png files")
        name = str(meta.get("camera", folder.name))
        intrinsics = meta.get("intrinsics")
        base_from_camera = meta.get("base_from_camera")
        times_s = meta.get("timestamps_s") or [i / float(meta.get("fps", 30.0)) for i in range(len(indices))]
        if len(times_s) != len(indices):
            raise CameraError(f"{meta_path}: {len(times_s)} timestamps_s for {len(indices)} frames")
        frames = []
        for index in indices:
            rgb = np.asarray(Image.open(folder / f"rgb_{index:06d}.png").convert("RGB"))
            depth_path = folder / f"depth_{index:06d}.npy"
            depth = np.load(depth_path, allow_pickle=False).astype(np.float32) if depth_path.exists() else None
            frames.append(CameraFrame(name, rgb, depth, intrinsics, 0.0, index, base_from_camera))
        return cls(name, frames, times_s, realtime)

    def read(self, timeout_s: float = 1.0) -> CameraFrame:
        """The next frame (``realtime``: the newest one due); ``timeout_s`` is unused, the frames are in memory."""
        now = time.monotonic()
        if self._start_s is None:
            self._start_s = now
        if self.realtime:
            elapsed_s = now - self._start_s
            index = max(int(np.searchsorted(self._times_s, elapsed_s, side="right")) - 1, 0)
            if self._next >= len(self._frames) and elapsed_s > self._times_s[-1] + self._period_s:
                raise RecordingEnded(f"recorded camera {self.name!r}: all {len(self._frames)} frames were replayed")
            self._next = max(self._next, index + 1)
            stamp = self._start_s + self._times_s[index]
        else:
            if self._next >= len(self._frames):
                raise RecordingEnded(f"recorded camera {self.name!r}: all {len(self._frames)} frames were read")
            index, self._next = self._next, self._next + 1
            stamp = max(now, np.nextafter(self._last_stamp, np.inf))
        self._last_stamp = stamp
        frame = self._frames[index]
        return CameraFrame(
            frame.name,
            frame.rgb,
            frame.depth_m,
            frame.intrinsics,
            float(stamp),
            frame.frame_index,
            frame.base_from_camera,
            frame.world_from_camera,
        )

    def close(self) -> None:
        """Nothing to release: the frames live in memory."""


def write_frame_folder(folder: str | Path, frames: Sequence[CameraFrame]) -> Path:
    """Write frames (one camera) as ``rgb_NNNNNN.png``, ``depth_NNNNNN.npy`` and ``camera.json``."""
    if not frames:
        raise CameraError("write_frame_folder needs at least one frame")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(frames):
        Image.fromarray(frame.rgb).save(folder / f"rgb_{i:06d}.png")
        if frame.depth_m is not None:
            np.save(folder / f"depth_{i:06d}.npy", frame.depth_m, allow_pickle=False)
    first = frames[0]
    meta = {
        "camera": first.name,
        "intrinsics": None if first.intrinsics is None else as_intrinsics(first.intrinsics).tolist(),
        "base_from_camera": None if first.base_from_camera is None else as_transform(first.base_from_camera).tolist(),
        "timestamps_s": [f.timestamp_s for f in frames],
    }
    (folder / FOLDER_META).write_text(json.dumps(meta, indent=1))
    return folder
