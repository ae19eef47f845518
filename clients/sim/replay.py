"""``homer replay``: render a recorded episode to an MP4 for inspection.

Each frame shows the chosen camera views side by side (scaled by an integer factor) above a
caption strip with the step, the step's mode (colour-coded: keypose blue, dense green,
terminate red) and the measured gripper opening (0 open ... 1 closed) as text and a bar.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from homer.clients.sim.video import compose_frame, default_font, open_video

from homer_policy.data.store import MODES, Episode, open_dataset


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
    return compose_frame(views, caption, MODES[int(modes[step])], float(gripper_opening[step]), scale, font)


def replay(
    path: str, episode_index: int, out: str, fps: float | None, cameras: tuple[str, ...] | None, scale: int
) -> dict[str, object]:
    """Write episode ``episode_index`` of the dataset at ``path`` to ``out``; returns what was written."""
    from tqdm import tqdm

    dataset = open_dataset(path)
    episode = dataset.episode(episode_index)
    cameras = cameras or dataset.meta.cameras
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


def _run(args: argparse.Namespace) -> int:
    cameras = tuple(c.strip() for c in args.cameras.split(",") if c.strip()) if args.cameras else None
    try:
        result = replay(args.dataset, args.episode, args.out, args.fps, cameras, args.scale)
    except (FileNotFoundError, ValueError, IndexError) as exc:  # DatasetError is a ValueError
        print(f"homer replay: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {result['out']}: episode {result['episode']}, {result['frames']} frames at {result['fps']:g} fps, {result['size'][0]}x{result['size'][1]}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("replay", help="render a recorded episode to an MP4", description=__doc__)
    parser.add_argument("dataset", help="path of the dataset (a HoMeR zarr store directory)")
    parser.add_argument(
        "--episode",
        type=int,
        default=0,
        help="episode index in the dataset's episode list (default 0; negative counts from the end)",
    )
    parser.add_argument("--out", required=True, help="output MP4 path")
    parser.add_argument(
        "--fps", type=float, default=None, help="frames per second (default: the dataset's control rate)"
    )
    parser.add_argument(
        "--cameras", default=None, help="comma-separated cameras to show, left to right (default: all of the dataset's)"
    )
    parser.add_argument("--scale", type=int, default=2, help="integer upscaling of the camera images (default 2)")
    parser.set_defaults(func=_run)
