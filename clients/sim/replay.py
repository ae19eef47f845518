"""``homer replay``: render a recorded episode to an MP4 for inspection (``video``'s layout)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from homer.clients.sim.video import compose_frame, default_font, open_video
from homer_client.vocabulary import PolicyMode
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.store import Episode, open_dataset


def _camera_list(text: str) -> tuple[str, ...]:
    """``"wrist,base1"`` -> ``("wrist", "base1")``."""
    return tuple(c.strip() for c in text.split(",") if c.strip())


@dataclass(frozen=True)
class ReplayConfig:
    """Which episode ``homer replay`` renders, and how."""

    dataset: Path = field(metadata=option(positional=True, metavar="DATASET"))
    """path of the dataset (a HoMeR zarr store directory)"""
    out: Path = field(metadata=option(metavar="MP4"))
    """output MP4 path"""
    episode: int = 0
    """episode index in the dataset's episode list (negative counts from the end)"""
    fps: float | None = None
    """frames per second (default: the dataset's control rate)"""
    cameras: tuple[str, ...] | None = field(default=None, metadata=option(parse=_camera_list, metavar="A,B"))
    """comma-separated cameras to show, left to right (default: all of the dataset's)"""
    scale: int = 2
    """integer upscaling of the camera images"""


def render_frame(
    episode: Episode,
    step: int,
    cameras: tuple[str, ...],
    scale: int,
    font: object,
    modes: np.ndarray,
    gripper_opening: np.ndarray,
) -> np.ndarray:
    """(H', W', 3) uint8 frame of ``step``: camera views in a row, caption strip below, padded to 16."""
    views = [np.asarray(episode[f"rgb/{cam}"][step]) for cam in cameras]
    caption = f"step {step:4d}/{len(modes) - 1}"
    mode = PolicyMode.from_label(modes[step]).value
    return compose_frame(views, caption, mode, float(gripper_opening[step]), scale, font)


def replay(config: ReplayConfig) -> dict[str, object]:
    """Write the episode ``config`` names to ``config.out``; returns what was written."""
    dataset = open_dataset(config.dataset)
    episode = dataset.episode(config.episode)
    cameras = config.cameras or dataset.meta.cameras
    scale, fps, out = config.scale, config.fps, config.out
    unknown = [c for c in cameras if c not in dataset.meta.cameras]
    if unknown:
        raise ValueError(f"cameras {unknown} are not in the dataset (it has {list(dataset.meta.cameras)})")
    if scale < 1:
        raise ValueError(f"--scale must be >= 1, got {scale}")
    fps = float(fps if fps is not None else dataset.meta.control_hz)
    if fps <= 0:
        raise ValueError(f"--fps must be positive, got {fps}")
    font = default_font(scale)
    modes = episode.modes()
    gripper_opening = np.asarray(episode["gripper_opening"][:])
    frame_shape: tuple[int, ...] = ()
    with open_video(out, fps) as writer:
        for step in tqdm(range(episode.num_steps), desc=f"replay {episode.name}", unit="frame"):
            frame = render_frame(episode, step, tuple(cameras), scale, font, modes, gripper_opening)
            frame_shape = frame.shape
            writer.append_data(frame)
    return {
        "out": str(out),
        "episode": episode.name,
        "frames": episode.num_steps,
        "fps": fps,
        "size": [frame_shape[1], frame_shape[0]],
    }


def _run(config: ReplayConfig) -> int:
    try:
        result = replay(config)
    except (FileNotFoundError, ValueError, IndexError) as exc:  # DatasetError is a ValueError
        print(f"homer replay: {exc}", file=sys.stderr)
        return 2
    width, height = result["size"]  # type: ignore[misc]
    print(
        f"wrote {result['out']}: episode {result['episode']}, {result['frames']} frames at {result['fps']:g} fps, "
        f"{width}x{height}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="render a recorded episode to an MP4",
        description="Render one recorded episode to an MP4: the camera views side by side, the step's mode and "
        "the gripper opening below.",
        usage="%(prog)s DATASET --out MP4 [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, ReplayConfig)
    parser.set_defaults(func=lambda args: _run(config_from_args(ReplayConfig, args)))
