"""Base-camera extrinsics from an ArUco marker held in the gripper (eye-to-hand), and ICP between cameras.

Frames: ``base`` (the robot base), ``camera`` (OpenCV axes: x right, y down, z forward), ``gripper``
(the end effector whose pose forward kinematics gives), ``marker`` (the marker's centre, x right,
y up on its printed face, z out of it; OpenCV's ArUco convention). Pose ``i`` gives
``A_i = base_from_gripper_i`` (kinematics) and ``C_i = camera_from_marker_i`` (PnP); the unknowns
``X = base_from_camera`` and ``Y = gripper_from_marker`` satisfy ``A_i Y = X C_i`` for every ``i``.
As upstream HoMeR: id 0 of ``DICT_4X4_50``, 50 mm side. Extrinsics are stored as JSON, never pickle.
"""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

MARKER_DICTIONARY = cv2.aruco.DICT_4X4_50
MARKER_ID = 0
MARKER_LENGTH_M = 0.05
MIN_POSES = 3


def marker_corners_m(marker_length_m: float = MARKER_LENGTH_M) -> np.ndarray:
    """(4, 3) corners in the marker frame, in ArUco's order: top-left, top-right, bottom-right, bottom-left."""
    h = 0.5 * marker_length_m
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class MarkerDetection:
    """Marker ``MARKER_ID`` seen in one image: its (4, 2) pixel corners and ``camera_from_marker`` (4, 4)."""

    corners_px: np.ndarray
    camera_from_marker: np.ndarray


def detect_marker(
    rgb: np.ndarray,
    intrinsics: np.ndarray,
    marker_length_m: float = MARKER_LENGTH_M,
    distortion: np.ndarray | None = None,
) -> MarkerDetection | None:
    """Marker ``MARKER_ID`` in an (H, W, 3) uint8 RGB image and its pose (``solvePnP``, IPPE_SQUARE); None if unseen."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), parameters)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return None
    for marker_corners, marker_id in zip(corners, ids.flatten()):
        if int(marker_id) != MARKER_ID:
            continue
        corners_px = marker_corners.reshape(4, 2).astype(np.float64)
        dist = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64)
        ok, rvec, tvec = cv2.solvePnP(
            marker_corners_m(marker_length_m), corners_px, np.asarray(intrinsics, np.float64), dist,
            flags=cv2.SOLVEPNP_IPPE_SQUARE,
        )  # fmt: skip
        if not ok:
            return None
        return MarkerDetection(corners_px, pose_matrix(rvec.ravel(), tvec.ravel()))
    return None


def pose_matrix(rotvec: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform from a rotation vector (rad) and a translation (m)."""
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    transform[:3, 3] = translation
    return transform


def _project_so3(matrix: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(matrix)
    return u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt


def solve_ax_yb_linear(base_from_gripper: np.ndarray, camera_from_marker: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form ``(X, Y)`` of ``A_i Y = X C_i``: rotations from the null space of the stacked
    ``(I (x) R_A) vec(R_Y) - (R_C^T (x) I) vec(R_X) = 0``, then translations from the linear least squares
    ``R_A t_Y - t_X = R_X t_C - t_A``."""
    rows = [
        np.hstack([np.kron(np.eye(3), a[:3, :3]), -np.kron(c[:3, :3].T, np.eye(3))])
        for a, c in zip(base_from_gripper, camera_from_marker)
    ]
    null = np.linalg.svd(np.vstack(rows))[2][-1]
    rot_y, rot_x = null[:9].reshape(3, 3, order="F"), null[9:].reshape(3, 3, order="F")
    if np.linalg.det(rot_x) < 0:
        rot_x, rot_y = -rot_x, -rot_y
    rot_x, rot_y = _project_so3(rot_x), _project_so3(rot_y)
    lhs = np.vstack([np.hstack([a[:3, :3], -np.eye(3)]) for a in base_from_gripper])
    rhs = np.concatenate([rot_x @ c[:3, 3] - a[:3, 3] for a, c in zip(base_from_gripper, camera_from_marker)])
    t_y_x = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    base_from_camera, gripper_from_marker = np.eye(4), np.eye(4)
    base_from_camera[:3, :3], base_from_camera[:3, 3] = rot_x, t_y_x[3:]
    gripper_from_marker[:3, :3], gripper_from_marker[:3, 3] = rot_y, t_y_x[:3]
    return base_from_camera, gripper_from_marker


def _as_params(transform: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(transform[:3, :3]).as_rotvec(), transform[:3, 3]])


@dataclass(frozen=True)
class EyeToHandSolution:
    """``base_from_camera`` and ``gripper_from_marker`` (4, 4) and how well they explain the detections."""

    base_from_camera: np.ndarray
    gripper_from_marker: np.ndarray
    reprojection_rms_px: float
    translation_residuals_m: np.ndarray = field(repr=False)
    """per pose, ``|t(A_i Y) - t(X C_i)|``"""
    rotation_residuals_deg: np.ndarray = field(repr=False)
    """per pose, the angle of ``(A_i Y)^-1 X C_i``"""


def solve_eye_to_hand(
    base_from_gripper: np.ndarray,
    detections: list[MarkerDetection],
    intrinsics: np.ndarray,
    marker_length_m: float = MARKER_LENGTH_M,
) -> EyeToHandSolution:
    """``X``, ``Y`` from N >= 3 poses: the closed form, refined by robust (soft L1) least squares on the
    corners' reprojection error (the corners ``Y`` puts in the marker frame, seen through ``X^-1 A_i``)."""
    base_from_gripper = np.asarray(base_from_gripper, dtype=np.float64)
    if len(detections) < MIN_POSES or len(base_from_gripper) != len(detections):
        raise ValueError(
            f"calibration needs the marker detected in at least {MIN_POSES} poses, one gripper pose each; "
            f"got {len(detections)} detections and {len(base_from_gripper)} gripper poses"
        )
    camera_from_marker = np.stack([d.camera_from_marker for d in detections])
    x0, y0 = solve_ax_yb_linear(base_from_gripper, camera_from_marker)
    corners_marker = np.hstack([marker_corners_m(marker_length_m), np.ones((4, 1))])
    observed = np.stack([d.corners_px for d in detections])
    intrinsics = np.asarray(intrinsics, dtype=np.float64)

    def project(params: np.ndarray) -> np.ndarray:
        camera_from_base = np.linalg.inv(pose_matrix(params[:3], params[3:6]))
        gripper_from_marker = pose_matrix(params[6:9], params[9:12])
        points = np.einsum(
            "ij,njk,kl,ml->nmi", camera_from_base, base_from_gripper, gripper_from_marker, corners_marker
        )
        pixels = np.einsum("ij,nmj->nmi", intrinsics, points[..., :3])
        return pixels[..., :2] / pixels[..., 2:3]

    initial = np.concatenate([_as_params(x0), _as_params(y0)])
    # soft_l1: a corner pixels off (blur, a glint) weighs less than the rest; below 1 px it is least squares.
    fit = least_squares(lambda p: (project(p) - observed).ravel(), initial, loss="soft_l1", f_scale=1.0)
    base_from_camera = pose_matrix(fit.x[:3], fit.x[3:6])
    gripper_from_marker = pose_matrix(fit.x[6:9], fit.x[9:12])
    predicted = base_from_gripper @ gripper_from_marker
    measured = base_from_camera @ camera_from_marker
    difference = np.linalg.inv(predicted) @ measured
    return EyeToHandSolution(
        base_from_camera=base_from_camera,
        gripper_from_marker=gripper_from_marker,
        reprojection_rms_px=float(np.sqrt(np.mean(np.sum((project(fit.x) - observed) ** 2, axis=-1)))),
        translation_residuals_m=np.linalg.norm(predicted[:, :3, 3] - measured[:, :3, 3], axis=1),
        rotation_residuals_deg=np.degrees(Rotation.from_matrix(difference[:, :3, :3]).magnitude()),
    )


def save_extrinsics(path: str | Path, camera: str, solution: EyeToHandSolution, extra: dict | None = None) -> None:
    """JSON: the camera's name, ``base_from_camera`` (4x4 rows), ``gripper_from_marker``, residuals, the date
    and ``extra`` (JSON values, e.g. the ICP fitness)."""
    record = {
        "camera": camera,
        "base_from_camera": solution.base_from_camera.tolist(),
        "gripper_from_marker": solution.gripper_from_marker.tolist(),
        "reprojection_rms_px": solution.reprojection_rms_px,
        "translation_residuals_m": solution.translation_residuals_m.tolist(),
        "rotation_residuals_deg": solution.rotation_residuals_deg.tolist(),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        **(extra or {}),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(record, indent=2) + "\n")


def load_extrinsics(path: str | Path) -> tuple[str, np.ndarray, dict]:
    """``(camera, base_from_camera (4, 4), the whole record)`` from a file ``save_extrinsics`` wrote."""
    record = json.loads(Path(path).read_text())
    base_from_camera = np.asarray(record["base_from_camera"], dtype=np.float64)
    if base_from_camera.shape != (4, 4):
        raise ValueError(f"{path}: base_from_camera must be 4x4, got shape {base_from_camera.shape}")
    return record["camera"], base_from_camera, record


@dataclass(frozen=True)
class IcpResult:
    """``target_from_source`` (4, 4); ``fitness``: share of source points within ``max_distance_m`` of the
    target after alignment; ``inlier_rmse_m`` over those points."""

    target_from_source: np.ndarray
    fitness: float
    inlier_rmse_m: float


def icp_point_to_point(
    source_points: np.ndarray, target_points: np.ndarray, max_distance_m: float = 0.02, iterations: int = 50
) -> IcpResult:
    """Point-to-point ICP of (N, 3) ``source_points`` onto (M, 3) ``target_points`` (both in one frame, e.g.
    the base's): nearest neighbours within ``max_distance_m``, then the Kabsch fit, until it stops moving."""
    source = np.asarray(source_points, dtype=np.float64)
    tree = cKDTree(np.asarray(target_points, dtype=np.float64))
    target_from_source = np.eye(4)
    for _ in range(iterations):
        moved = source @ target_from_source[:3, :3].T + target_from_source[:3, 3]
        distance, index = tree.query(moved, distance_upper_bound=max_distance_m)
        inlier = np.isfinite(distance)
        if inlier.sum() < 3:
            break
        step = _kabsch(moved[inlier], tree.data[index[inlier]])
        target_from_source = step @ target_from_source
        if np.linalg.norm(step[:3, 3]) < 1e-7 and np.linalg.norm(step[:3, :3] - np.eye(3)) < 1e-7:
            break
    moved = source @ target_from_source[:3, :3].T + target_from_source[:3, 3]
    distance, _ = tree.query(moved, distance_upper_bound=max_distance_m)
    inlier = np.isfinite(distance)
    rmse = float(np.sqrt(np.mean(distance[inlier] ** 2))) if inlier.any() else float("inf")
    return IcpResult(target_from_source, float(inlier.mean()), rmse)


def _kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform minimising ``sum |T source - target|^2``."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - source_mean).T @ (target - target_mean))
    rotation = vt.T @ np.diag([1.0, 1.0, np.linalg.det(vt.T @ u.T)]) @ u.T
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation, target_mean - rotation @ source_mean
    return transform
