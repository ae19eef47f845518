"""``homer keypoints annotate``: label a dataset's keypose steps with the point a keypoint backend
names for the episode's prompt, so that HoMeR-Cond trains on what that backend really gives.

Each episode gets ``keypoints/prompted_point_world`` (T, 3), world frame (m), NaN where there is none.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import grpc
import numpy as np
from homer.clients.evaluation.salient import local_keypoint_locator
from homer_client.channel import token_or_env
from homer_client.keypoints import LOCATE_CAMERAS, KeypointClient, first_point_world, observation_frames
from numpy.typing import NDArray
from tqdm import tqdm

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.data.readers import PROMPTED_POINT_KEY
from homer_policy.data.store import DatasetError, Episode, open_dataset, write_annotation

Locator = Callable[[str, dict], "NDArray[np.float64] | None"]
"""``(prompt, observation) -> point world (3,)`` or ``None`` when the backend found nothing."""

DEFAULT_MAX_DISTANCE_M = 0.10
ANNOTATION_GROUP, POINT_ARRAY = PROMPTED_POINT_KEY.split("/")


@dataclass(frozen=True)
class AnnotateConfig:
    """Which dataset ``homer keypoints annotate`` labels, and with which backend."""

    data: Path = field(metadata=option(metavar="DIR"))
    """dataset store directory (written by homer collect)"""
    backend: Literal["color", "molmo"] = "color"  # not oracle: datasets store no segmentation
    """backend: in-process, or the one the --server should use"""
    server: str | None = field(default=None, metadata=option(metavar="HOST:PORT"))
    """ask this keypoint server instead"""
    token: str | None = None
    """the server's bearer token (default: $HOMER_TOKEN if set)"""
    prompt: str | None = None
    """object prompt for every episode (default: each episode's)"""
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M
    """points farther from the annotated salient point are stored as missing"""
    overwrite: bool = False
    """replace existing prompted points"""
    progress: bool = True
    """show a progress bar"""


@dataclass
class EpisodeAnnotation:
    """One episode's prompted points and how many of its keypose steps got one."""

    episode: str
    prompt: str
    points_world: NDArray[np.float64]  # (T, 3), NaN where none
    annotated: int  # keypose steps asked
    located: int  # of those, with a point within max_distance_m
    too_far: int  # of those, with a point farther than max_distance_m
    offsets_m: list[NDArray[np.float64]] = field(default_factory=list)  # point - salient, located steps


def keypose_steps(episode: Episode) -> list[tuple[int, int]]:
    """``(step, keypose row)`` for every step of every keypose segment ``[start, end)``."""
    table = episode.keyposes()
    return [
        (t, k)
        for k in range(table["start_step"].shape[0])
        for t in range(int(table["start_step"][k]), int(table["end_step"][k]))
    ]


def recorded_observation(episode: Episode, step: int, cameras: Sequence[str]) -> dict[str, Any]:
    """The per-camera ``rgb``, ``depth``, ``intrinsics`` and ``world_from_camera`` of ``step``."""
    missing = [cam for cam in cameras for key in ("rgb", "depth") if episode.get(f"{key}/{cam}") is None]
    if missing:
        raise DatasetError(
            f"episode {episode.name} has no rgb/depth for camera(s) {sorted(set(missing))}; it has {episode.keys()}"
        )
    return {
        "rgb": {cam: np.asarray(episode[f"rgb/{cam}"][step]) for cam in cameras},
        "depth": {cam: np.asarray(episode[f"depth/{cam}"][step]) for cam in cameras},
        "intrinsics": {cam: episode.intrinsics(cam, step) for cam in cameras},
        "world_from_camera": {cam: np.asarray(episode[f"world_from_camera/{cam}"][step]) for cam in cameras},
    }


def annotate_episode(
    episode: Episode,
    locate: Locator,
    prompt: str | None = None,
    cameras: Sequence[str] = LOCATE_CAMERAS,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
) -> EpisodeAnnotation:
    """Ask ``locate`` at every keypose step of ``episode``, with the recorded base camera frames and
    ``prompt`` (else the episode's ``prompt`` attr, which ``homer collect`` records).

    The best located point is kept if it lies within ``max_distance_m`` of the segment's annotated
    salient point; a point farther away names another object (one the prompt also fits, or a
    miss) and stays NaN, like steps outside keypose segments and steps where the backend found
    nothing or pointed at a pixel without valid depth.
    """
    prompt = prompt or str(episode.attrs.get("prompt") or "")
    if not prompt:
        raise DatasetError(f"episode {episode.name} records no prompt; pass one (--prompt 'green cube')")
    salient = episode.keyposes()["salient_point_world"]
    points = np.full((episode.num_steps, 3), np.nan)
    steps = keypose_steps(episode)
    result = EpisodeAnnotation(episode.name, prompt, points, annotated=len(steps), located=0, too_far=0)
    for step, k in steps:
        try:
            point = locate(prompt, recorded_observation(episode, step, cameras))
        except LookupError:  # the pointed pixel has no valid depth near it: no 3D point at this step
            point = None
        if point is None:
            continue
        point = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)):
            continue
        offset = point - salient[k]
        if float(np.linalg.norm(offset)) > max_distance_m:
            result.too_far += 1
            continue
        points[step] = point
        result.located += 1
        result.offsets_m.append(offset)
    return result


def annotate_dataset(
    path: str,
    locate: Locator,
    backend: str,
    prompt: str | None = None,
    server: str = "",
    cameras: Sequence[str] = LOCATE_CAMERAS,
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M,
    overwrite: bool = False,
    progress: bool = True,
) -> list[EpisodeAnnotation]:
    """Annotate every complete episode of the dataset at ``path`` and store the points.

    Each episode's points are written atomically (``write_annotation``) with the attrs ``prompt``,
    ``backend``, ``server`` (its address, or "" in-process), ``cameras``, ``max_distance_m``,
    ``annotated`` and ``located``. Episodes that already have prompted points are refused unless
    ``overwrite`` (before any is written). Returns one :class:`EpisodeAnnotation` per episode.
    """
    if not max_distance_m > 0:
        raise ValueError(f"max_distance_m must be positive, got {max_distance_m}")
    dataset = open_dataset(path)
    if not overwrite:
        done = [ep.name for ep in dataset if ep.get(PROMPTED_POINT_KEY) is not None]
        if done:
            raise DatasetError(
                f"{len(done)} episode(s) of {path} already have prompted points ({done[0]}, ...); "
                "pass --overwrite to replace them"
            )
    results = []
    for episode in tqdm(list(dataset), desc="annotate", unit="episode", disable=not progress):
        result = annotate_episode(episode, locate, prompt, cameras, max_distance_m)
        write_annotation(
            path,
            episode.name,
            ANNOTATION_GROUP,
            {POINT_ARRAY: result.points_world},
            {
                "prompt": result.prompt,
                "backend": backend,
                "server": server,
                "cameras": list(cameras),
                "max_distance_m": float(max_distance_m),
                "annotated": result.annotated,
                "located": result.located,
            },
            overwrite=overwrite,
        )
        results.append(result)
    return results


def summary(results: Sequence[EpisodeAnnotation]) -> dict[str, Any]:
    """Counts, and the mean / std of (prompted point - annotated salient point) in metres."""
    offsets = np.array([o for r in results for o in r.offsets_m]).reshape(-1, 3)
    return {
        "episodes": len(results),
        "keypose_steps": sum(r.annotated for r in results),
        "located": sum(r.located for r in results),
        "too_far": sum(r.too_far for r in results),
        "offset_mean_m": offsets.mean(axis=0).round(4).tolist() if len(offsets) else None,
        "offset_std_m": offsets.std(axis=0).round(4).tolist() if len(offsets) else None,
    }


def server_locator(client: Any, backend: str) -> Locator:
    """A :data:`Locator` asking a keypoint server (``homer_client.keypoints.KeypointClient``)
    for ``backend``'s point. The server's "no valid depth" answer (no 3D point at this step)
    is a miss (``LookupError``); every other error ends the run."""

    def locate(prompt: str, obs: dict) -> NDArray[np.float64] | None:
        try:
            reply = client.locate(prompt, observation_frames(obs), backend=backend)
        except grpc.RpcError as exc:
            # FAILED_PRECONDITION is also "this backend cannot run here": only the server's
            # NoValidDepthError is a miss.
            if exc.code() == grpc.StatusCode.FAILED_PRECONDITION and "no valid depth" in (exc.details() or ""):
                raise LookupError(exc.details()) from None
            raise
        return first_point_world(reply.points)

    return locate


# --------------------------------------------------------------------------- CLI


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the ``annotate`` subcommand to ``homer keypoints``."""
    parser = sub.add_parser(
        "annotate",
        help="store the keypoint backend's point for every keypose step of a dataset (HoMeR-Cond training)",
        description="Store the point a keypoint backend (in-process or on a --server) names for each episode's "
        "prompt at every keypose step of a dataset, for HoMeR-Cond training (docs/policies.md).",
        usage="%(prog)s --data DIR [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, AnnotateConfig)
    parser.set_defaults(func=lambda args: annotate(config_from_args(AnnotateConfig, args)))


def annotate(config: AnnotateConfig) -> int:
    """Annotate ``config.data`` and print the summary as one JSON object; 2 on a bad dataset or server error."""
    client = None
    try:
        if config.server:
            client = KeypointClient(config.server, token=token_or_env(config.token))
            locate = server_locator(client, config.backend)
        else:
            locate = local_keypoint_locator(config.backend)
        results = annotate_dataset(
            str(config.data),
            locate,
            config.backend,
            config.prompt,
            server=config.server or "",
            max_distance_m=config.max_distance_m,
            overwrite=config.overwrite,
            progress=config.progress,
        )
    except (FileNotFoundError, DatasetError, ValueError, grpc.RpcError) as exc:
        print(f"homer keypoints annotate: {exc}", file=sys.stderr)
        return 2
    finally:
        if client is not None:
            client.close()
    print(
        json.dumps(
            {"data": str(config.data), "backend": config.backend, "server": config.server or "", **summary(results)}
        )
    )
    return 0
