"""Decoding and validation of policy-service requests; every check raises ``ValueError`` naming the
field (the server answers ``INVALID_ARGUMENT``).

Sizes are checked before anything reads the contents. Inputs no robot measures are refused rather
than turned into non-finite outputs by a model trained in a room: world-frame positions (end
effector, salient point, cloud) within ``MAX_WORKSPACE_M`` (100 m) of the origin, a gripper opening
in [0, 1] (0 open, 1 closed), a measured quaternion (w x y z) of unit norm.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from homer_client import wire
from homer_client.v1 import common_pb2, policy_pb2
from homer_client.vocabulary import PolicyMode, proprio_vector
from numpy.typing import NDArray

POINT_CLOUD_COLUMNS = "x y z (world, m), r g b (in [0, 1])"
MAX_WORKSPACE_M = 100.0  # largest distance of a world-frame position from the world origin
GRIPPER_SLACK = 1e-3  # gripper openings this far outside [0, 1] (rounding) are accepted
QUATERNION_NORM_TOLERANCE = 1e-2  # | |q| - 1 | allowed for a measured orientation
MAX_FRAMES = 16  # camera frames in one observation
MAX_JOINT_VALUES = 64  # Proprioception.q
_COLOR_SLACK = 1e-3  # colours a little outside [0, 1] (rounding) are accepted


# --------------------------------------------------------------------------- sizes


def check_act_sizes(request: policy_pb2.ActRequest) -> None:
    """Bounds on every string and repeated field of an ``ActRequest``, before anything reads them.

    Names (session id, cameras) at most ``vocabulary.MAX_NAME_CHARS`` characters, ``MAX_FRAMES`` frames,
    poses of at most 3 + 4 values, a salient point of at most 3, ``q`` of at most ``MAX_JOINT_VALUES``.
    ``Reset``'s session id and prompt are checked by ``SessionStore.reset``."""
    wire.check_text(request.session_id, "session_id")
    observation = request.observation
    _check_count(observation.salient_point_world, 3, "observation.salient_point_world")
    if len(observation.frames) > MAX_FRAMES:
        raise ValueError(f"observation.frames: at most {MAX_FRAMES} frames, got {len(observation.frames)}")
    for index, frame in enumerate(observation.frames):
        wire.check_text(frame.name, f"observation.frames[{index}].name")
        wire.check_text(frame.rgb.format, f"observation.frames[{index}].rgb.format")
    cloud = observation.point_cloud
    wire.check_text(cloud.dtype, "observation.point_cloud.dtype")
    _check_count(cloud.shape, 2, "observation.point_cloud.shape")
    proprio = observation.proprio
    for name in ("ee_pose_world", "ee_pose_base"):
        pose = getattr(proprio, name)
        _check_count(pose.position, 3, f"observation.proprio.{name}.position")
        _check_count(pose.quaternion, 4, f"observation.proprio.{name}.quaternion")
    _check_count(proprio.base_pose, 3, "observation.proprio.base_pose")
    _check_count(proprio.q, MAX_JOINT_VALUES, "observation.proprio.q")


def _check_count(values: Sequence[object], most: int, field: str) -> None:
    if len(values) > most:
        raise ValueError(f"{field}: at most {most} values, got {len(values)}")


# --------------------------------------------------------------------------- mode


def mode_from_request(request: policy_pb2.ActRequest) -> PolicyMode:
    """The decision the request asks for: ``keypose`` or ``dense``; the client (its agent) owns the mode.

    ``MODE_UNSPECIFIED`` (a message without the field) and ``MODE_TERMINATE`` are refused."""
    mode = wire.policy_mode_from_proto(request.policy_mode, "policy_mode")
    if mode is PolicyMode.TERMINATE:
        raise ValueError(
            "policy_mode: MODE_TERMINATE asks for no decision (the client ends its episode itself); "
            "ask for MODE_KEYPOSE or MODE_DENSE"
        )
    return mode


# --------------------------------------------------------------------------- contents


def proprio_from_request(proprio: policy_pb2.Proprioception, field: str = "observation.proprio") -> NDArray[np.float32]:
    """The policies' (8,) proprioception from ``ee_pose_world`` and ``gripper_opening``, in range."""
    if not proprio.HasField("ee_pose_world"):
        raise ValueError(f"{field}.ee_pose_world: missing (the end-effector pose in the world frame)")
    pose_field = f"{field}.ee_pose_world"
    position, quaternion = wire.pose_from_proto(proprio.ee_pose_world, pose_field, normalize=False)
    _check_workspace(position, f"{pose_field}.position")
    scale = float(np.max(np.abs(quaternion)))  # > 0: pose_from_proto refuses a zero quaternion
    norm = scale * float(np.linalg.norm(quaternion / scale))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(
            f"{pose_field}.quaternion: a measured orientation must be a unit (w, x, y, z) quaternion "
            f"(norm within {QUATERNION_NORM_TOLERANCE:g} of 1), got norm {norm:.6g}"
        )
    gripper = float(proprio.gripper_opening)
    if not np.isfinite(gripper):
        raise ValueError(f"{field}.gripper_opening: must be finite (0 = open, 1 = closed), got {gripper}")
    if not -GRIPPER_SLACK <= gripper <= 1.0 + GRIPPER_SLACK:
        raise ValueError(f"{field}.gripper_opening: must be in [0, 1] (0 = open, 1 = closed), got {gripper:g}")
    return proprio_vector(np.concatenate([position, quaternion]), gripper)


def point_cloud_from_request(
    observation: policy_pb2.Observation, field: str = "observation.point_cloud"
) -> NDArray[np.float32]:
    """The float32 (N, 6) cloud, checked: shape, dtype, finite, in the workspace, colours in [0, 1]."""
    if not observation.HasField("point_cloud"):
        raise ValueError(f"{field}: missing (keypose mode needs a float32 N x 6 cloud: {POINT_CLOUD_COLUMNS})")
    cloud = wire.tensor_to_numpy(observation.point_cloud, field)
    if cloud.dtype != np.float32:
        raise ValueError(f"{field}: expected dtype float32, got {cloud.dtype}")
    if cloud.ndim != 2 or cloud.shape[1] != 6 or cloud.shape[0] == 0:
        raise ValueError(f"{field}: expected shape N x 6 with N >= 1 ({POINT_CLOUD_COLUMNS}), got {list(cloud.shape)}")
    bad = np.argwhere(~np.isfinite(cloud))
    if bad.size:
        row, column = (int(v) for v in bad[0])
        raise ValueError(
            f"{field}: {len(bad)} non-finite values (first at point {row}, column {column}: {cloud[row, column]})"
        )
    distance = np.linalg.norm(cloud[:, :3].astype(np.float64), axis=1)
    far = np.flatnonzero(distance > MAX_WORKSPACE_M)
    if far.size:
        raise ValueError(
            f"{field}: {far.size} points farther than {MAX_WORKSPACE_M:g} m from the world origin "
            f"(first: point {int(far[0])} at {distance[far[0]]:.6g} m)"
        )
    colors = cloud[:, 3:]
    low, high = float(colors.min()), float(colors.max())
    if low < -_COLOR_SLACK or high > 1.0 + _COLOR_SLACK:
        raise ValueError(
            f"{field}: colours (columns 3..5) must be in [0, 1], got [{low:g}, {high:g}]"
            + (" -- divide 8-bit colours by 255" if high > 1.5 else "")
        )
    return cloud


def salient_point_from_request(
    values: Sequence[float], field: str = "observation.salient_point_world"
) -> NDArray[np.float64] | None:
    """``None`` for an empty field, else the (3,) world point, finite and in the workspace."""
    if len(values) == 0:
        return None
    if len(values) != 3:
        raise ValueError(f"{field}: expected 3 values (x y z, world, m) or none, got {len(values)}")
    point = np.asarray(list(values), dtype=np.float64)
    if not np.all(np.isfinite(point)):
        raise ValueError(f"{field}: must be finite, got {point.tolist()}")
    _check_workspace(point, field)
    return point


def _check_workspace(position: NDArray[np.float64], field: str) -> None:
    distance = float(np.linalg.norm(position / MAX_WORKSPACE_M)) * MAX_WORKSPACE_M  # no overflow for 1e308
    if distance > MAX_WORKSPACE_M:
        raise ValueError(
            f"{field}: must be within {MAX_WORKSPACE_M:g} m of the world origin, got {distance:.6g} m "
            f"({position.tolist()})"
        )


def images_from_frames(
    observation: policy_pb2.Observation, cameras: Sequence[str], field: str = "observation.frames"
) -> NDArray[np.uint8]:
    """The RGB frames of exactly ``cameras``, stacked in that order: uint8 (C, H, W, 3)."""
    names = [frame.name for frame in observation.frames]
    repeated = sorted({name for name in names if names.count(name) > 1})
    missing = [camera for camera in cameras if camera not in names]
    unknown = [name for name in names if name not in cameras]
    if repeated or missing or unknown:
        problems = [
            f"{label} [{', '.join(wire.preview(v) for v in values)}]"
            for label, values in (("missing", missing), ("unknown", unknown), ("repeated", repeated))
            if values
        ]
        got = ", ".join(wire.preview(name) for name in names)
        raise ValueError(
            f"{field}: the dense policy reads one frame from each of the cameras {list(cameras)}; "
            f"got [{got}] ({'; '.join(problems)})"
        )
    by_name: dict[str, NDArray[np.uint8]] = {}
    for index, frame in enumerate(observation.frames):
        if not frame.HasField("rgb"):
            raise ValueError(f"{field}[{index}] ({frame.name}).rgb: missing")
        by_name[frame.name] = wire.image_to_numpy(frame.rgb, f"{field}[{index}] ({frame.name}).rgb")
    sizes = {name: image.shape[:2] for name, image in by_name.items()}
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{name} {h}x{w}" for name, (h, w) in sizes.items())
        raise ValueError(
            f"{field}: every camera must have the same height x width (the dense policy takes any size and "
            f"resizes it); got {listed}"
        )
    return np.stack([by_name[camera] for camera in cameras])


def pose_message(position: NDArray[np.floating], quaternion: NDArray[np.floating], field: str) -> common_pb2.Pose:
    """A ``Pose`` of a policy output sent bit for bit (the policies' quaternions are unit already;
    renormalising them would change the last bit of some values). Non-finite output is a fault
    of the server (``RuntimeError``, answered ``INTERNAL``): its inputs were checked."""
    position = np.asarray(position, dtype=np.float64)
    quaternion = np.asarray(quaternion, dtype=np.float64)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))):
        raise RuntimeError(f"{field}: the policy produced non-finite values {position.tolist()} {quaternion.tolist()}")
    if abs(float(np.linalg.norm(quaternion)) - 1.0) > 1e-9:
        return wire.pose_to_proto(position, quaternion, field)
    return common_pb2.Pose(position=position.tolist(), quaternion=quaternion.tolist())
