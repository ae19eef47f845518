"""Random observations for the policy-server tests, and ones on which batching cannot change a keypose.

A keypose position is the mean over the top-k salient points; where the k-th and (k+1)-th
saliencies nearly tie, the float rounding of a batched forward pass (or of another CPU) can swap
which points vote and move the answer by centimetres. :func:`clear_keypose_obs` picks an
observation whose gap is at least ``GAP`` (relative), far above any rounding (about 1e-7).
"""

from __future__ import annotations

import numpy as np
from homer_client.geometry import quat_from_rotvec

from homer_policy.keypose.policy import KeyposePolicy
from tests.tiny_policies import IMAGE_HW

GAP = 1e-3  # relative gap required between the k-th and (k+1)-th saliency of a keypose request


def make_obs(seed: int) -> dict:
    """A random observation: cloud around the normaliser's centre, unit ee quaternion, 3 cameras."""
    rng = np.random.default_rng(seed)
    cloud = np.concatenate(
        [rng.uniform([0.2, -0.3, 0.1], [0.8, 0.3, 0.7], (200, 3)), rng.uniform(0.0, 1.0, (200, 3))], axis=1
    ).astype(np.float32)
    quaternion = quat_from_rotvec(rng.normal(size=3))
    return {
        "point_cloud": cloud,
        "ee_pose_world": np.concatenate([rng.uniform([0.3, -0.2, 0.3], [0.7, 0.2, 0.6]), quaternion]),
        "gripper_opening": float(rng.uniform()),
        "rgb": {cam: rng.integers(0, 256, (*IMAGE_HW, 3), dtype=np.uint8) for cam in ("base1", "base2", "wrist")},
    }


def proprio(obs: dict) -> np.ndarray:
    return np.concatenate([obs["ee_pose_world"], [obs["gripper_opening"]]]).astype(np.float32)


def clear_keypose_obs(
    keypose: KeyposePolicy, seed: int, salient: bool, points: int = 200
) -> tuple[dict, np.ndarray | None]:
    """An observation (and salient point or None) from ``seed`` on whose top-k saliency the
    policy has a clear gap, so that no float rounding can change which points vote."""
    k = keypose.config.top_k
    for attempt in range(seed, seed + 50):
        obs = make_obs(attempt)
        cloud = obs["point_cloud"][:points].copy()
        point = None
        if salient:  # a cluster around the salient point, so that more than k used points are near it
            point = np.array([0.5, 0.0, 0.4])
            cluster = np.arange(0, points, max(1, points // 24))
            cloud[cluster, :3] = point + np.random.default_rng(attempt).uniform(-0.012, 0.012, (len(cluster), 3))
        obs["point_cloud"] = cloud
        saliency = np.sort(keypose.predict(cloud, proprio(obs), point).saliency)[::-1]
        if saliency[k - 1] - saliency[k] > GAP * saliency[k - 1]:
            return obs, point
    raise AssertionError(f"no observation with a clear top-{k} gap near seed {seed}")
