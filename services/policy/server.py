"""``homer.v1.PolicyService`` over a keypose policy and an optional dense policy.

Sessions (:mod:`services.policy.sessions`): ``Reset`` starts one (mode ``keypose``, the
diffusion noise stream seeded from ``seed``, the prompt kept); ``Act`` answers one decision of
it:

- ``keypose``: :meth:`KeyposePolicy.predict` on ``observation.point_cloud`` (float32 N x 6,
  world frame) and the proprioception (8,) = ee position world (3), ee quaternion wxyz (4),
  gripper opening (1) -- exactly :func:`homer_policy.agent.proprio_from_obs` of
  ``{ee_pose_world, gripper_opening}`` -- and, for HoMeR-Cond, ``salient_point_world`` (3)
  if given (without it the model's own saliency decides; an unconditioned model ignores it).
  Returns ``target_pose_world``, ``gripper`` (probability closed) and ``next_mode``.
- ``dense``: :meth:`DensePolicy.predict` on one RGB frame per camera of the dense config,
  stacked in the config's camera order (frames may arrive in any order), with the session's
  own ``torch.Generator``; returns the first ``execute_steps`` actions of the chunk as
  ``DeltaAction`` (world-frame delta position, delta rotation ``quat_from_rotvec(dr)``,
  absolute gripper, the mode after that action). The response's ``next_mode`` is the mode of
  the next decision when the chunk is executed as :class:`homer_policy.agent.HybridAgent`
  does (:func:`homer_policy.agent.chunk_plan`: only the first action when the mode after it is
  not ``dense``, then that mode; else all of them, then ``dense``).
- ``terminate``: no inference; the answer's mode is ``terminate``.

``mode = ""`` runs the session's current mode; after each answer the session's mode is the
answer's ``next_mode``. Because a session's noise stream is its own, session ``s`` reset with
seed ``k`` draws the same chunks as an in-process ``DensePolicy`` after ``reseed(k)`` (or
``DensePolicy.from_checkpoint(..., seed=k)``) given the same inputs.

Threading: handler threads run different sessions in parallel; each session's ``lock``
serialises its own calls. The models are shared and each one is guarded by its own lock, so
at most one keypose and one dense inference run at a time (a torch module is read-only in
inference, but parallel CPU forwards would only fight over the same cores, and a GPU runs them
one after the other anyway); request decoding and validation run outside the model locks.
``inference_time_ms`` is the server-side compute of the call: decoding, validation and the
model, without the time spent waiting for the model lock.

Status codes (the server keeps serving after each):

- ``INVALID_ARGUMENT``: input that does not match the loaded models, with what was expected --
  a point cloud that is not float32 N x 6 (N >= 1; the keypose policy uses every point up to
  ``num_points`` and a fixed random subset of a larger cloud), non-finite values, colours
  outside [0, 1], a salient point that is not 3 finite values, missing / unknown / repeated
  cameras, frames of different sizes (the dense policy accepts any H x W, the same for every
  camera, and resizes to its ``resize_hw``, reported by ``GetInfo``), undecodable image or
  tensor bytes, a missing or bad pose, an unknown mode or bad session id;
- ``NOT_FOUND``: an unknown (or pushed out) session: call ``Reset``;
- ``FAILED_PRECONDITION``: a dense decision on a server without a dense checkpoint.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import grpc
import numpy as np
from numpy.typing import NDArray

from homer import wire
from homer.geometry import quat_from_rotvec
from homer.v1 import common_pb2, policy_pb2, policy_pb2_grpc
from homer_policy.agent import MODES, chunk_plan, proprio_from_obs
from services.policy.sessions import DEFAULT_MAX_SESSIONS, Session, SessionStore, UnknownSessionError
from services.server import translate_errors

if TYPE_CHECKING:
    from homer_policy.dense.policy import DensePolicy
    from homer_policy.keypose.policy import KeyposePolicy

SERVICE_NAME = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name
POINT_CLOUD_COLUMNS = "x y z (world, m), r g b (in [0, 1])"
_COLOR_SLACK = 1e-3  # colours a little outside [0, 1] (rounding) are accepted


# --------------------------------------------------------------------------- request decoding


def proprio_from_request(proprio: policy_pb2.Proprioception, field: str = "observation.proprio") -> NDArray[np.float32]:
    """The policies' (8,) proprioception from ``ee_pose_world`` and ``gripper_opening``."""
    if not proprio.HasField("ee_pose_world"):
        raise ValueError(f"{field}.ee_pose_world: missing (the end-effector pose in the world frame)")
    position, quaternion = wire.pose_from_proto(proprio.ee_pose_world, f"{field}.ee_pose_world", normalize=False)
    gripper = float(proprio.gripper_opening)
    if not np.isfinite(gripper):
        raise ValueError(f"{field}.gripper_opening: must be finite (0 = open, 1 = closed), got {gripper}")
    values = np.concatenate([position, quaternion, [gripper]])
    if np.any(np.abs(values) > np.finfo(np.float32).max):  # finite as doubles, infinite as the model's float32
        raise ValueError(f"{field}: ee_pose_world and gripper_opening must fit float32, got {values.tolist()}")
    return proprio_from_obs({"ee_pose_world": values[:7], "gripper_opening": gripper})


def point_cloud_from_request(observation: policy_pb2.Observation, field: str = "observation.point_cloud") -> NDArray[np.float32]:
    """The float32 (N, 6) cloud, checked: shape, dtype, finite, colours in [0, 1]."""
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
    colors = cloud[:, 3:]
    low, high = float(colors.min()), float(colors.max())
    if low < -_COLOR_SLACK or high > 1.0 + _COLOR_SLACK:
        raise ValueError(
            f"{field}: colours (columns 3..5) must be in [0, 1], got [{low:g}, {high:g}]"
            + (" -- divide 8-bit colours by 255" if high > 1.5 else "")
        )
    return cloud


def salient_point_from_request(values: Sequence[float], field: str = "observation.salient_point_world") -> NDArray[np.float64] | None:
    """``None`` for an empty field, else the (3,) world point, finite."""
    if len(values) == 0:
        return None
    point = np.asarray(list(values), dtype=np.float64)
    if point.shape != (3,):
        raise ValueError(f"{field}: expected 3 values (x y z, world, m) or none, got {point.size}")
    if not np.all(np.isfinite(point)):
        raise ValueError(f"{field}: must be finite, got {point.tolist()}")
    return point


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
            f"{label} {values}"
            for label, values in (("missing", missing), ("unknown", unknown), ("repeated", repeated))
            if values
        ]
        raise ValueError(
            f"{field}: the dense policy reads one frame from each of the cameras {list(cameras)}; "
            f"got {names} ({'; '.join(problems)})"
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


def _pose_message(position: NDArray[np.floating], quaternion: NDArray[np.floating], field: str) -> common_pb2.Pose:
    """A ``Pose`` of a policy output sent bit for bit (the policies' quaternions are unit already;
    renormalising them would change the last bit of some values)."""
    position = np.asarray(position, dtype=np.float64)
    quaternion = np.asarray(quaternion, dtype=np.float64)
    if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))):
        raise RuntimeError(f"{field}: the policy produced non-finite values {position.tolist()} {quaternion.tolist()}")
    if abs(float(np.linalg.norm(quaternion)) - 1.0) > 1e-9:
        return wire.pose_to_proto(position, quaternion, field)
    return common_pb2.Pose(position=position.tolist(), quaternion=quaternion.tolist())


def _mode_of_request(mode: str, session: Session) -> str:
    if mode == "":
        return session.mode
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {list(MODES)} or '' (the session's current mode), got {mode!r}")
    return mode


# --------------------------------------------------------------------------- the servicer


class PolicyServicer(policy_pb2_grpc.PolicyServiceServicer):
    """Serves ``Reset``, ``Act`` and ``GetInfo``; see the module docstring."""

    def __init__(
        self,
        keypose: KeyposePolicy,
        dense: DensePolicy | None = None,
        keypose_checkpoint: str = "",
        dense_checkpoint: str = "",
        max_sessions: int = DEFAULT_MAX_SESSIONS,
    ) -> None:
        from homer_policy.dense.policy import DensePolicy
        from homer_policy.keypose.policy import KeyposePolicy

        if not isinstance(keypose, KeyposePolicy):
            raise ValueError(f"the keypose policy must be a KeyposePolicy, got {type(keypose).__name__}")
        if dense is not None and not isinstance(dense, DensePolicy):
            raise ValueError(f"the dense policy must be a DensePolicy or None, got {type(dense).__name__}")
        self.keypose = keypose
        self.dense = dense
        self.keypose_checkpoint = str(keypose_checkpoint)
        self.dense_checkpoint = str(dense_checkpoint) if dense is not None else ""
        make_generator: Callable[[int], Any] = dense.make_generator if dense is not None else (lambda seed: None)
        self.sessions = SessionStore(make_generator, max_sessions)
        self._keypose_lock = threading.Lock()
        self._dense_lock = threading.Lock()

    # -- Reset ---------------------------------------------------------------------------------
    @translate_errors
    def Reset(self, request: policy_pb2.ResetRequest, context: grpc.ServicerContext) -> policy_pb2.ResetResponse:
        session = self.sessions.reset(request.session_id, request.prompt, request.seed)
        return policy_pb2.ResetResponse(session_id=session.session_id)

    # -- Act -----------------------------------------------------------------------------------
    @translate_errors
    def Act(self, request: policy_pb2.ActRequest, context: grpc.ServicerContext) -> policy_pb2.ActResponse:
        if not request.session_id:
            raise ValueError("session_id: empty; call Reset first and send the session_id it returns")
        try:
            session = self.sessions.get(request.session_id)
        except UnknownSessionError as exc:
            context.abort(grpc.StatusCode.NOT_FOUND, str(exc))
        with session.lock:
            if request.sequence and request.sequence == session.last_sequence:
                return session.last_response  # a retry: answered already, the session stays put
            if request.sequence and request.sequence < session.last_sequence:
                raise ValueError(
                    f"sequence: {request.sequence} is older than this session's last answered call "
                    f"({session.last_sequence}); sequences count the session's Act calls from 1 after Reset"
                )
            mode = _mode_of_request(request.mode, session)
            if mode == "terminate":
                response = policy_pb2.ActResponse(mode="terminate", next_mode="terminate")
            else:
                if mode == "dense" and self.dense is None:
                    context.abort(
                        grpc.StatusCode.FAILED_PRECONDITION,
                        "dense mode: this server has no dense policy (start it with --dense CKPT_DIR or "
                        "--policy DIR holding DIR/dense)",
                    )
                if not request.HasField("observation"):
                    raise ValueError(f"observation: missing ({mode} mode needs one)")
                if mode == "keypose":
                    response = self._act_keypose(request.observation)
                    session.keypose_decisions += 1
                else:
                    response = self._act_dense(request.observation, session)
                    session.dense_chunks += 1
            session.mode = response.next_mode
            session.acts += 1
            if request.sequence:
                session.last_sequence, session.last_response = int(request.sequence), response
        return response

    def _act_keypose(self, observation: policy_pb2.Observation) -> policy_pb2.ActResponse:
        started = time.perf_counter()
        cloud = point_cloud_from_request(observation)
        proprio = proprio_from_request(observation.proprio)
        salient = salient_point_from_request(observation.salient_point_world)
        decoded = time.perf_counter()
        with self._keypose_lock:
            computing = time.perf_counter()
            prediction = self.keypose.predict(cloud, proprio, salient)
            computed = time.perf_counter()
        response = policy_pb2.ActResponse(
            mode="keypose",
            target_pose_world=_pose_message(prediction.position, prediction.quaternion, "target_pose_world"),
            gripper=float(prediction.gripper),
            next_mode=MODES[int(prediction.next_mode)],
        )
        response.inference_time_ms = 1e3 * ((decoded - started) + (computed - computing) + (time.perf_counter() - computed))
        return response

    def _act_dense(self, observation: policy_pb2.Observation, session: Session) -> policy_pb2.ActResponse:
        assert self.dense is not None
        started = time.perf_counter()
        images = images_from_frames(observation, self.dense.config.cameras)
        proprio = proprio_from_request(observation.proprio)
        decoded = time.perf_counter()
        with self._dense_lock:
            computing = time.perf_counter()
            prediction = self.dense.predict(images, proprio, generator=session.generator)
            computed = time.perf_counter()
        steps = self.dense.config.execute_steps
        response = policy_pb2.ActResponse(mode="dense")
        for index, (action, mode_index) in enumerate(zip(prediction.actions[:steps], prediction.modes[:steps])):
            response.chunk.add(
                delta=_pose_message(action[:3], quat_from_rotvec(action[3:6]), f"chunk[{index}].delta"),
                gripper=float(action[6]),
                next_mode=MODES[int(mode_index)],
            )
        _, response.next_mode = chunk_plan([MODES[int(m)] for m in prediction.modes[:steps]], steps)
        response.inference_time_ms = 1e3 * ((decoded - started) + (computed - computing) + (time.perf_counter() - computed))
        return response

    # -- GetInfo -------------------------------------------------------------------------------
    @translate_errors
    def GetInfo(self, request: policy_pb2.PolicyInfoRequest, context: grpc.ServicerContext) -> policy_pb2.PolicyInfo:
        keypose_config = self.keypose.config
        info = policy_pb2.PolicyInfo(
            keypose_checkpoint=self.keypose_checkpoint,
            keypose_preset=self.keypose.preset,
            conditioned=bool(keypose_config.conditioned),
            num_points=int(keypose_config.num_points),
        )
        if self.dense is not None:
            dense_config = self.dense.config
            info.dense_checkpoint = self.dense_checkpoint
            info.dense_preset = self.dense.preset
            info.cameras.extend(dense_config.cameras)
            info.image_height, info.image_width = (int(v) for v in dense_config.resize_hw)
            info.chunk_execute_steps = int(dense_config.execute_steps)
        return info


def add_to_server(servicer: PolicyServicer) -> tuple[Callable[[Any, grpc.Server], None], PolicyServicer]:
    """The ``(add_fn, servicer)`` pair ``services.server.build_server`` takes."""
    return policy_pb2_grpc.add_PolicyServiceServicer_to_server, servicer
