"""The benchmarks' demonstrations: collected where missing (:func:`ensure_data`), and annotated
with a keypoint backend's prompted points where a run trains on them (:func:`ensure_prompted_points`).
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import grpc
import numpy as np
from homer.clients.benchmark.stages import BenchmarkError
from homer.clients.evaluation.salient import local_keypoint_locator
from homer.clients.keypoints.annotate import ANNOTATION_GROUP, annotate_dataset, server_locator, summary
from homer.clients.sim.collect import CollectConfig, collect
from homer_client.channel import token_or_env
from homer_client.keypoints import KeypointClient

from homer_policy.data.readers import PROMPTED_POINT_KEY
from homer_policy.data.store import DatasetError, open_dataset

if TYPE_CHECKING:
    from homer.clients.benchmark.settings import ServicesConfig


_LOGGER = logging.getLogger(__name__)

Control = Literal["whole_body", "base_arm"]  # the demonstrations' control (``homer collect --control``)


# What a fingerprint leaves out: the camera arrays (large, and fixed by the recorded states and the
# image size) and the prompted points (a run's stamp names their backend).
FINGERPRINT_SKIPPED = ("rgb/", "depth/", "point_cloud", "keypoints/")


@dataclass(frozen=True)
class DataInfo:
    path: Path
    episodes: int  # complete episodes in the store (training uses the first ``demos``)
    image_size: int
    seeds: list[int]
    fingerprint: str = ""  # :func:`demos_fingerprint` of the first ``demos`` episodes


def demos_fingerprint(episodes: list[Any]) -> str:
    """SHA-256 over ``episodes``' names, seeds and recorded arrays (states, actions and their
    annotations, not ``FINGERPRINT_SKIPPED``): demonstrations recorded again into the same folder,
    by a changed expert say, have another fingerprint."""
    digest = hashlib.sha256()
    for episode in episodes:
        digest.update(f"{episode.name}\0{episode.seed}\0".encode())
        for key in episode.keys():
            if key.startswith(FINGERPRINT_SKIPPED):
                continue
            array = np.ascontiguousarray(episode[key][...])
            digest.update(f"{key}\0{array.dtype.str}\0{array.shape}\0".encode())
            digest.update(array.tobytes())
    return digest.hexdigest()


def _open_demos(path: Path, demos: int, task: str, control: str) -> Any:
    """The dataset at ``path`` (None if absent), checked to start with ``demos`` episodes of ``task``
    recorded with ``control``."""
    if not path.exists():
        return None
    try:
        dataset = open_dataset(path)
        for episode in list(dataset)[:demos]:
            if episode.task != task:
                raise BenchmarkError(
                    f"--data {path}: episode {episode.name} is a {episode.task!r} demonstration; this folder is for "
                    f"{task!r} demonstrations only (choose another --data)"
                )
            if episode.control() != control:
                raise BenchmarkError(
                    f"--data {path}: episode {episode.name} is a {episode.control()} demonstration; this folder is "
                    f"for {control} demonstrations only (choose another --data)"
                )
    except DatasetError as exc:
        raise BenchmarkError(f"--data {path}: {exc}") from None
    return dataset


def ensure_data(
    path: Path, task: str, demos: int, *, image_size: int, no_collect: bool, control: Control = "whole_body"
) -> DataInfo:
    """``demos`` demonstrations of ``task`` at ``path``, collecting the missing ones from scene seed 0
    up (``homer collect`` skips the seeds the store holds); ``control`` is the expert's control."""
    dataset = _open_demos(path, demos, task, control)
    have = len(dataset) if dataset is not None else 0
    if have < demos:
        flag = f" --control {control}" if control != "whole_body" else ""
        if no_collect:
            raise BenchmarkError(
                f"--data {path} holds {have} demonstrations, {demos} needed, and --no-collect forbids collecting "
                f"(run `homer collect --task {task}{flag} --episodes {demos} --seed-start 0 --out {path}` "
                "or drop --no-collect)"
            )
        collection = CollectConfig(
            task=task, out=path, episodes=demos, seed_start=0, image_size=image_size, control=control
        )
        if dataset is not None:  # more of the same: the store's image size and cloud size
            collection = replace(
                collection, image_size=int(dataset.meta.image_size[0]), num_points=int(dataset.meta.num_points)
            )
        code = collect(collection)
        dataset = _open_demos(path, demos, task, control)
        if code != 0 or dataset is None or len(dataset) < demos:
            raise RuntimeError(f"collecting {demos - have} {task} demonstrations into {path} failed (exit code {code})")
    assert dataset is not None
    first = list(dataset)[:demos]
    return DataInfo(
        path, len(dataset), int(dataset.meta.image_size[0]), [e.seed for e in first], demos_fingerprint(first)
    )


def ensure_prompted_points(data: DataInfo, backend: str, services: ServicesConfig) -> str:
    """Annotate ``data`` with ``backend``'s points unless it already is; the backend."""
    episodes = list(open_dataset(data.path))
    have = {
        ep.group_attrs(ANNOTATION_GROUP).get("backend") if ep.get(PROMPTED_POINT_KEY) is not None else None
        for ep in episodes
    }
    if have == {backend}:
        return backend
    others = sorted(b for b in have if b not in (None, backend))
    if others:
        raise BenchmarkError(
            f"--data {data.path} has prompted points from the {others[0]!r} keypoint backend, and the cells use "
            f"{backend!r}; run `homer keypoints annotate --data {data.path} --backend {backend} --overwrite`"
        )
    where = f"the keypoint server at {services.keypoints}" if services.remote else "in-process"
    _LOGGER.info("homer benchmark: annotating %s with the %r keypoint backend (%s)", data.path, backend, where)
    client = None
    try:
        if services.remote:  # the cells' own keypoint server (MolMo's weights need not be here)
            client = KeypointClient(
                services.keypoints,
                token=token_or_env(services.token),
                timeout_s=max(services.timeout_s, KeypointClient.default_timeout_s),
            )
            results = annotate_dataset(
                str(data.path), server_locator(client, backend), backend, server=services.keypoints, overwrite=True
            )
        else:
            results = annotate_dataset(str(data.path), local_keypoint_locator(backend), backend, overwrite=True)
    except (DatasetError, grpc.RpcError) as exc:
        raise BenchmarkError(
            f"annotating --data {data.path} with the {backend!r} keypoint backend ({where}): {exc}"
        ) from None
    finally:
        if client is not None:
            client.close()
    _LOGGER.info("homer benchmark: prompted points %s", json.dumps(summary(results)))
    return backend
