"""Where HoMeR-Cond's salient point comes from in an evaluation: the task's true object centre
(an upper bound) or a keypoint backend asked with the prompt."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from homer_client.keypoints import first_point_world, observation_frames

from homer_keypoints.backends import BackendOptions, BackendRegistry, Frame
from homer_keypoints.locate import locate


def oracle_salient_point(env: Any) -> Callable[[dict], np.ndarray]:
    """The true centre of the object the task names (an upper bound for HoMeR-Cond)."""
    return lambda obs: np.asarray(env.task.target_point_world(env.model, env.data), dtype=np.float64)


def keypoint_salient_point(
    locator: Callable[[str, dict], np.ndarray | None], prompt: str
) -> Callable[[dict], np.ndarray | None]:
    """Ask a keypoint backend for the prompt's object; ``None`` (no conditioning) if it finds nothing."""
    return lambda obs: locator(prompt, obs)


def local_keypoint_locator(backend_name: str = "color") -> Callable[[str, dict], np.ndarray | None]:
    """In-process keypoint backend on the observation's base cameras (same code as the server)."""
    backend = BackendRegistry([backend_name], BackendOptions()).get(backend_name)

    def _locate(prompt: str, obs: dict) -> np.ndarray | None:
        frames = [
            Frame(
                name=f["name"],
                rgb=f["rgb"],
                depth_m=f["depth"],
                intrinsics=f["intrinsics"],
                world_from_camera=f["world_from_camera"],
            )
            for f in observation_frames(obs)
        ]
        return first_point_world(locate(backend, prompt, frames).points)

    return _locate
