"""Default segments for a recording, so that a person checks and corrects rather than starts blank.

A recording that already has labels (a scripted demonstration: keyposes, or modes other than
dense) keeps them. A recording without (teleoperation: every step dense) is cut by
:func:`default_segments`:

1. the commanded end-effector speed ``v_t = |p_{t+1} - p_t| * control_hz`` (m/s, world, from
   ``action/ee_target_world``);
2. dense around every gripper change (``|g_t - g_{t-1}| > gripper_change``): ``grasp_window_s``
   before and after it, grown on both sides while ``v_t < slow_speed_m_s`` (the slow approach
   and retreat of a grasp);
3. terminate: the still steps (``v_t < slow_speed_m_s``) at the end, at least one;
4. each remaining run is a free-space move: a keypose segment if it lasts ``min_keypose_s`` and
   covers ``min_keypose_m``, else dense. Its kind is ``base`` when the end effector moves less
   than ``base_arm_ratio`` times the base's travel relative to the base (a decoupled base move:
   the arm rides along), else ``arm``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from homer.clients.annotate.timeline import ARM, BASE, EpisodeLabels, Segment

from homer_policy.data.readers import DENSE, KEYPOSE, TERMINATE
from homer_policy.data.store import Episode


@dataclass(frozen=True)
class SegmentationConfig:
    """Thresholds of the default segmentation."""

    slow_speed_m_s: float = 0.05
    """below this commanded end-effector speed the hand is fine-positioning, not travelling"""
    gripper_change: float = 0.25
    """a step-to-step change of the gripper command this large is a grasp or a release"""
    grasp_window_s: float = 0.5
    """dense at least this long before and after a gripper change"""
    min_keypose_s: float = 0.5
    """shorter free-space moves stay dense"""
    min_keypose_m: float = 0.05
    """free-space moves covering less stay dense"""
    base_arm_ratio: float = 0.25
    """a move is the base's when the hand moves less than this share of the base's travel, base frame"""


def _speed_m_s(ee_target_world: np.ndarray, control_hz: float) -> np.ndarray:
    """(T,) commanded speed from step t to t + 1 (the last step: 0)."""
    positions = np.asarray(ee_target_world, dtype=np.float64)[:, :3]
    speed = np.zeros(positions.shape[0])
    speed[:-1] = np.linalg.norm(np.diff(positions, axis=0), axis=1) * control_hz
    return speed


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` of every run of True in ``mask``."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _base_from_world_positions(positions_world: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    """(T, 3) positions in the base frame: ``R_z(-theta) (p - [x, y, 0])`` per step."""
    shifted = positions_world - np.c_[base_pose[:, :2], np.zeros(len(base_pose))]
    cos, sin = np.cos(base_pose[:, 2]), np.sin(base_pose[:, 2])
    return np.c_[cos * shifted[:, 0] + sin * shifted[:, 1], -sin * shifted[:, 0] + cos * shifted[:, 1], shifted[:, 2]]


def default_segments(
    ee_target_world: np.ndarray,
    gripper_command: np.ndarray,
    base_pose: np.ndarray,
    control_hz: float,
    config: SegmentationConfig = SegmentationConfig(),
) -> EpisodeLabels:
    """Segments of a recording without labels (the steps in the module doc); every keypose
    without a salient point. Inputs: (T, 7) commanded poses world, (T,) gripper commands in
    [0, 1], (T, 3) base x, y (m), theta (rad) world, steps per second."""
    targets = np.asarray(ee_target_world, dtype=np.float64)
    gripper = np.asarray(gripper_command, dtype=np.float64)
    base = np.asarray(base_pose, dtype=np.float64)
    T = targets.shape[0]
    if T == 0 or gripper.shape != (T,) or base.shape != (T, 3) or targets.shape != (T, 7):
        raise ValueError(f"need (T, 7) targets, (T,) gripper and (T, 3) base poses, T > 0; got {targets.shape}")
    speed = _speed_m_s(targets, control_hz)
    slow = speed < config.slow_speed_m_s
    dense = np.zeros(T, dtype=bool)
    window = int(round(config.grasp_window_s * control_hz))
    for change in np.flatnonzero(np.abs(np.diff(gripper)) > config.gripper_change) + 1:
        lo, hi = max(0, change - window), min(T, change + window)
        while lo > 0 and slow[lo - 1]:
            lo -= 1
        while hi < T and slow[hi]:
            hi += 1
        dense[lo:hi] = True
    terminate = np.zeros(T, dtype=bool)
    last = T - 1
    while last > 0 and slow[last - 1] and not dense[last - 1]:
        last -= 1
    terminate[last:] = True
    dense &= ~terminate

    labels = np.full(T, DENSE, dtype=np.int8)
    labels[terminate] = TERMINATE
    kinds = np.full(T, ARM, dtype=np.int8)
    in_base = _base_from_world_positions(targets[:, :3], base)
    for start, end in _runs(~dense & ~terminate):
        travelled = np.linalg.norm(targets[end - 1, :3] - targets[start, :3])
        if (end - start) / control_hz >= config.min_keypose_s and travelled >= config.min_keypose_m:
            labels[start:end] = KEYPOSE
            base_m = np.linalg.norm(base[end - 1, :2] - base[start, :2])
            arm_m = np.linalg.norm(in_base[end - 1] - in_base[start])
            kinds[start:end] = BASE if arm_m < config.base_arm_ratio * base_m else ARM
    cuts = [0, *(np.flatnonzero(np.diff(labels) != 0) + 1).tolist(), T]
    return EpisodeLabels(
        T,
        tuple(
            Segment(a, b, int(labels[a]), int(kinds[a]) if labels[a] == KEYPOSE else ARM)
            for a, b in zip(cuts[:-1], cuts[1:], strict=True)
        ),
    )


def recorded_labels(episode: Episode) -> EpisodeLabels | None:
    """The recording's own labels (``action/mode``, ``keyposes/``) if it has any, else ``None``."""
    mode = np.asarray(episode["action/mode"][:])
    table = {name: np.asarray(episode[f"keyposes/{name}"][:]) for name in ("start_step", "salient_point_world")}
    if table["start_step"].shape[0] == 0 and (mode == DENSE).all():
        return None
    return EpisodeLabels.from_arrays(mode, np.asarray(episode["action/segment"][:]), table)


def initial_labels(episode: Episode, config: SegmentationConfig = SegmentationConfig()) -> EpisodeLabels:
    """What a person starts from: the recording's labels, or :func:`default_segments` of it."""
    recorded = recorded_labels(episode)
    if recorded is not None:
        return recorded
    return default_segments(
        episode["action/ee_target_world"][:],
        episode["action/gripper"][:],
        episode["base_pose"][:],
        episode.meta.control_hz,
        config,
    )
