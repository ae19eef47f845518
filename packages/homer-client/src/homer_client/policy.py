"""Robot-side client of ``homer.v1.PolicyService`` (numpy, grpcio, protobuf and pillow only; no torch).

    with PolicyClient("127.0.0.1:50053") as policy:
        policy.reset(prompt="pick up the red cube", seed=0)       # one session per episode
        keypose = policy.act_keypose(obs, salient_point=None)     # .position .quaternion .gripper .next_mode
        chunk = policy.act_dense(obs)                              # .actions (H, 7 or 10) .modes (H,)

:class:`RemoteKeypose` and :class:`RemoteDense` are ``homer_policy.agent`` predictors over one
client, so the same ``HybridAgent`` runs in-process or remote. Retries, errors, lost sessions:
docs/services.md.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
import numpy as np
from numpy.typing import ArrayLike, NDArray

from homer_client import wire
from homer_client.channel import ServiceClient, ServiceError
from homer_client.geometry import quat_to_rotvec
from homer_client.v1 import common_pb2, policy_pb2, policy_pb2_grpc
from homer_client.vocabulary import (
    PROPRIO_DIM,
    PROPRIO_EE_POSE_WORLD,
    PROPRIO_GRIPPER_OPENING,
    ControlForm,
    ObsKey,
    PolicyMode,
)

LOST_SESSION_POLICIES: tuple[str, ...] = ("raise", "reset")


@dataclass(frozen=True)
class PolicyInfo:
    """What the server loaded (``GetInfo``); ``cameras`` is empty without a dense policy."""

    keypose_checkpoint: str
    dense_checkpoint: str
    keypose_preset: str
    dense_preset: str
    conditioned: bool  # HoMeR-Cond: uses the salient point
    num_points: int  # points the keypose model reads (a larger cloud is subsampled)
    cameras: tuple[str, ...]  # the dense policy's cameras, in its order
    image_hw: tuple[int, int]  # the size the dense policy resizes every frame to
    chunk_execute_steps: int  # actions per dense chunk
    control: ControlForm = ControlForm.WHOLE_BODY  # how the served policies' actions move the robot

    @property
    def has_dense(self) -> bool:
        return bool(self.cameras)


@dataclass(frozen=True)
class KeyposeAction:
    """A keypose decision: an absolute end-effector target in the world frame."""

    position: NDArray[np.float64]  # (3,) m
    quaternion: NDArray[np.float64]  # (4,) w x y z
    gripper: float  # probability that the gripper is closed at the target
    next_mode: PolicyMode
    inference_time_ms: float
    mode: PolicyMode = PolicyMode.KEYPOSE


@dataclass(frozen=True)
class DenseChunk:
    """A dense decision: the chunk of delta actions to execute, in order (H: ``chunk_execute_steps``).

    Whole-body rows (H, 7) are world-frame end-effector deltas; base + arm rows (H, 10) are a planar
    base delta in the base command's frame, then the arm target's delta in the base frame.
    """

    actions: NDArray[np.float64]  # (H, 7): delta position (m), delta rotation vector (rad), gripper;
    # base + arm (H, 10): base dx, dy (m), dtheta (rad), then those 7
    modes: NDArray[np.int64]  # (H,) PolicyMode.label of the mode after each action
    delta_quaternions: NDArray[np.float64]  # (H, 4) the deltas' rotations as sent (w x y z)
    next_mode: PolicyMode  # the next decision's mode (chunk_plan: the first action's if not dense, else dense)
    inference_time_ms: float
    mode: PolicyMode = PolicyMode.DENSE


def proprio_message(obs: Mapping[str, Any]) -> policy_pb2.Proprioception:
    """The ``Proprioception`` of an observation dict (``ee_pose_world`` and ``gripper_opening`` needed)."""
    for key in (ObsKey.EE_POSE_WORLD, ObsKey.GRIPPER_OPENING):
        if key not in obs:
            raise ValueError(f"obs[{key!r}]: missing (have {sorted(obs)})")
    message = policy_pb2.Proprioception(gripper_opening=float(obs[ObsKey.GRIPPER_OPENING]))
    for key, pose_message in (
        (ObsKey.EE_POSE_WORLD, message.ee_pose_world),
        (ObsKey.EE_POSE_BASE, message.ee_pose_base),
    ):
        if key in obs:
            pose = np.asarray(obs[key], dtype=np.float64)
            if pose.shape != (7,):
                raise ValueError(f"obs[{key!r}]: expected (7,) position + quaternion wxyz, got shape {pose.shape}")
            pose_message.CopyFrom(wire.pose_to_proto(pose[:3], pose[3:], key, normalize=False))
    if ObsKey.BASE_POSE in obs:
        message.base_pose.extend(np.asarray(obs[ObsKey.BASE_POSE], dtype=np.float64).reshape(-1).tolist())
    if ObsKey.Q in obs:
        message.q.extend(np.asarray(obs[ObsKey.Q], dtype=np.float64).reshape(-1).tolist())
    return message


def observation_message(
    obs: Mapping[str, Any],
    point_cloud: bool = False,
    cameras: Sequence[str] = (),
    salient_point: ArrayLike | None = None,
    image_format: str = "png",
) -> policy_pb2.Observation:
    """An ``Observation`` with the proprioception, and the cloud and/or the frames of ``cameras``."""
    message = policy_pb2.Observation(proprio=proprio_message(obs))
    if point_cloud:
        if ObsKey.POINT_CLOUD not in obs:
            raise ValueError("obs['point_cloud']: missing (a keypose decision needs the (N, 6) cloud)")
        cloud = np.asarray(obs[ObsKey.POINT_CLOUD])
        if cloud.dtype.kind != "f" or cloud.ndim != 2 or cloud.shape[1] != 6:
            raise ValueError(f"obs['point_cloud']: expected float (N, 6) xyz + rgb, got {cloud.dtype} {cloud.shape}")
        message.point_cloud.CopyFrom(wire.numpy_to_tensor(cloud.astype(np.float32, copy=False), "point_cloud"))
    if cameras:
        rgb = obs.get(ObsKey.RGB)
        if not isinstance(rgb, Mapping):
            raise ValueError(f"obs['rgb']: missing (a dense decision needs frames of {list(cameras)})")
        for camera in cameras:
            if camera not in rgb:
                raise ValueError(f"obs['rgb'] has no {camera!r} frame; the dense policy reads {list(cameras)}")
            message.frames.add(
                name=camera, rgb=wire.numpy_to_image(rgb[camera], image_format, field=f"rgb[{camera!r}]")
            )
    if salient_point is not None:
        point = np.asarray(salient_point, dtype=np.float64)
        if point.shape != (3,):
            raise ValueError(f"salient_point: expected (3,) world metres, got shape {point.shape}")
        message.salient_point_world.extend(point.tolist())
    return message


def pose_from_reply(pose: common_pb2.Pose, field: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(position (3,), quaternion (4,) w x y z)`` of a pose the server sent, checked.

    A quaternion that arrives unit (to 1e-12) is kept bit for bit, so remote answers equal the
    in-process policy's exactly; any other is normalised (``homer_client.wire.pose_from_proto``).
    """
    position, normalised = wire.pose_from_proto(pose, field)
    sent = np.array(pose.quaternion, dtype=np.float64)
    return position, sent if abs(float(np.linalg.norm(sent)) - 1.0) <= 1e-12 else normalised


class PolicyClient(ServiceClient):
    """A connection to one policy server and the current session; close it (or use ``with``).

    ``obs`` holds ``ee_pose_world`` (7,) and ``gripper_opening`` (0 open, 1 closed), optionally
    ``ee_pose_base``, ``base_pose`` and ``q``; ``point_cloud`` float32 (N, 6) for a keypose,
    ``rgb`` ``{camera: uint8 H x W x 3}`` for a chunk (only the server's dense cameras are sent, as
    ``image_format``: png lossless, jpeg smaller, raw fastest). Every ``Act`` names its mode: the
    caller, the agent, owns it. With ``on_lost_session="reset"`` a lost session (NOT_FOUND) is
    reset with the same id, prompt and seed and the call sent once more (``session_restarts``).
    """

    service = "policy"
    stub_class = policy_pb2_grpc.PolicyServiceStub

    def __init__(
        self,
        address: str,
        token: str | None = None,
        timeout_s: float | None = None,
        retry_deadline_s: float = 10.0,
        tls_ca_path: str | os.PathLike[str] | None = None,
        image_format: str = "png",
        on_lost_session: str = "raise",
        interceptors: Sequence[grpc.UnaryUnaryClientInterceptor] = (),
    ) -> None:
        if image_format not in wire.IMAGE_FORMATS:
            raise ValueError(f"image_format must be one of {list(wire.IMAGE_FORMATS)}, got {image_format!r}")
        if on_lost_session not in LOST_SESSION_POLICIES:
            raise ValueError(f"on_lost_session must be one of {list(LOST_SESSION_POLICIES)}, got {on_lost_session!r}")
        super().__init__(address, token, timeout_s, retry_deadline_s, tls_ca_path, interceptors)
        self.image_format = image_format
        self.on_lost_session = on_lost_session
        self.session_id = ""  # set by reset()
        self.session_restarts = 0  # lost sessions started again (on_lost_session="reset")
        self._started: tuple[str, str, int] | None = None  # (session id, prompt, seed) of the last reset()
        self._sequence = 0  # Act calls of the current session (ActRequest.sequence)
        self._info: PolicyInfo | None = None

    # -- calls ---------------------------------------------------------------------------------
    def info(self) -> PolicyInfo:
        """What the server loaded (asked once per client, then remembered)."""
        if self._info is None:
            reply: policy_pb2.PolicyInfo = self._call(self._stub.GetInfo, policy_pb2.PolicyInfoRequest(), "GetInfo")
            self._info = PolicyInfo(
                keypose_checkpoint=reply.keypose_checkpoint,
                dense_checkpoint=reply.dense_checkpoint,
                keypose_preset=reply.keypose_preset,
                dense_preset=reply.dense_preset,
                conditioned=reply.conditioned,
                num_points=reply.num_points,
                cameras=tuple(reply.cameras),
                image_hw=(reply.image_height, reply.image_width),
                chunk_execute_steps=reply.chunk_execute_steps,
                control=wire.control_form_from_proto(reply.control, "PolicyInfo.control"),
            )
        return self._info

    def reset(self, prompt: str = "", seed: int = 0, session_id: str = "") -> str:
        """Start (or restart) a session and make it the current one; returns its id.

        ``seed`` seeds the session's diffusion noise; ``session_id=""`` lets the server pick one.
        """
        reply: policy_pb2.ResetResponse = self._call(
            self._stub.Reset, policy_pb2.ResetRequest(session_id=session_id, prompt=prompt, seed=int(seed)), "Reset"
        )
        self.session_id = reply.session_id
        self._started = (reply.session_id, prompt, int(seed))
        self._sequence = 0
        return self.session_id

    def act(
        self, obs: Mapping[str, Any], mode: PolicyMode | str, salient_point: ArrayLike | None = None
    ) -> KeyposeAction | DenseChunk:
        """One decision of the current session in ``mode``, ``keypose`` or ``dense``: sends the
        point cloud (and ``salient_point``) for a keypose, the server's cameras' frames for a chunk."""
        mode = PolicyMode.parse(mode)
        if mode not in (PolicyMode.KEYPOSE, PolicyMode.DENSE):
            raise ValueError(f"mode: a decision is asked in keypose or dense mode, got {mode.value!r}")
        if not self.session_id:
            raise RuntimeError("no session: call reset() first")
        keypose = mode is PolicyMode.KEYPOSE
        observation = observation_message(
            obs,
            point_cloud=keypose,
            cameras=() if keypose else self.info().cameras,
            salient_point=salient_point if keypose else None,
            image_format=self.image_format,
        )
        # Retries inside ``_call`` resend this very request, sequence included: the server answers a
        # repeated sequence from its cache, so a retry never advances the session twice.
        self._sequence += 1
        request = policy_pb2.ActRequest(
            session_id=self.session_id,
            observation=observation,
            policy_mode=wire.policy_mode_to_proto(mode),
            sequence=self._sequence,
        )
        try:
            reply: policy_pb2.ActResponse = self._call(self._stub.Act, request, "Act")
        except ServiceError as exc:
            if not self._recoverable(exc):
                raise
            self._restart_session()
            self._sequence += 1
            request.sequence = self._sequence
            reply = self._call(self._stub.Act, request, "Act")
        return self._result(reply)

    def _recoverable(self, exc: ServiceError) -> bool:
        """A lost session (NOT_FOUND) this client started and may start again (``on_lost_session``)."""
        return (
            exc.code() == grpc.StatusCode.NOT_FOUND
            and self.on_lost_session == "reset"
            and self._started is not None
            and self._started[0] == self.session_id
        )

    def _restart_session(self) -> None:
        """``Reset`` the lost session again with its id, prompt and seed: its noise restarts from the seed."""
        assert self._started is not None
        session_id, prompt, seed = self._started
        self.reset(prompt=prompt, seed=seed, session_id=session_id)
        self.session_restarts += 1

    def act_keypose(self, obs: Mapping[str, Any], salient_point: ArrayLike | None = None) -> KeyposeAction:
        """A keypose decision on ``obs['point_cloud']`` (+ the salient point for HoMeR-Cond)."""
        result = self.act(obs, PolicyMode.KEYPOSE, salient_point)
        assert isinstance(result, KeyposeAction)
        return result

    def act_dense(self, obs: Mapping[str, Any]) -> DenseChunk:
        """A dense chunk on the frames of ``obs['rgb']`` the server's dense policy reads."""
        result = self.act(obs, PolicyMode.DENSE)
        assert isinstance(result, DenseChunk)
        return result

    @staticmethod
    def _result(reply: policy_pb2.ActResponse) -> KeyposeAction | DenseChunk:
        mode = wire.policy_mode_from_proto(reply.policy_mode, "the server's answer: policy_mode")
        next_mode = wire.policy_mode_from_proto(reply.next_policy_mode, "the server's answer: next_policy_mode")
        if mode is PolicyMode.KEYPOSE:
            position, quaternion = pose_from_reply(reply.target_pose_world, "target_pose_world")
            return KeyposeAction(position, quaternion, reply.gripper, next_mode, reply.inference_time_ms)
        if mode is PolicyMode.DENSE:
            base_width = _base_delta_width(reply.chunk)
            actions = np.empty((len(reply.chunk), base_width + 7))
            quaternions = np.empty((len(reply.chunk), 4))
            modes = np.empty(len(reply.chunk), dtype=np.int64)
            for i, step in enumerate(reply.chunk):
                delta_position, quaternions[i] = pose_from_reply(step.delta, f"chunk[{i}].delta")
                actions[i, :base_width] = step.base_delta
                actions[i, base_width : base_width + 3] = delta_position
                actions[i, base_width + 3 : base_width + 6] = quat_to_rotvec(quaternions[i])
                actions[i, base_width + 6] = step.gripper
                modes[i] = wire.policy_mode_from_proto(step.next_policy_mode, f"chunk[{i}].next_policy_mode").label
            return DenseChunk(actions, modes, quaternions, next_mode, reply.inference_time_ms)
        raise ValueError(f"the server answered a decision in mode {mode.value!r}; a decision is keypose or dense")


def _base_delta_width(chunk: Sequence[policy_pb2.DeltaAction]) -> int:
    """3 when every step of ``chunk`` carries a finite base delta (base + arm), 0 when none does;
    a ``ValueError`` naming the step otherwise."""
    widths = {len(step.base_delta) for step in chunk}
    if not widths <= {0, 3} or len(widths) > 1:
        lengths = [len(step.base_delta) for step in chunk]
        raise ValueError(
            "the server's answer: chunk[i].base_delta must be empty (whole-body) or dx, dy, dtheta (base + arm) "
            f"in every step alike, got lengths {lengths}"
        )
    for i, step in enumerate(chunk):
        if not np.all(np.isfinite(step.base_delta)):
            raise ValueError(f"the server's answer: chunk[{i}].base_delta must be finite, got {list(step.base_delta)}")
    return widths.pop() if widths else 0


# --------------------------------------------------------------------------- agent adapters


def _obs_from_proprio(proprio: ArrayLike) -> dict[str, Any]:
    """``{ee_pose_world, gripper_opening}`` of the policies' (8,) proprioception."""
    values = np.asarray(proprio, dtype=np.float64)
    if values.shape != (PROPRIO_DIM,):
        raise ValueError(f"proprio: expected (8,) ee position, quaternion wxyz, gripper; got shape {values.shape}")
    return {
        ObsKey.EE_POSE_WORLD: values[PROPRIO_EE_POSE_WORLD],
        ObsKey.GRIPPER_OPENING: float(values[PROPRIO_GRIPPER_OPENING]),
    }


class RemoteKeypose:
    """``homer_policy.agent.KeyposePredictor`` answered by the client's current session."""

    def __init__(self, client: PolicyClient) -> None:
        self.client = client

    def predict(
        self, point_cloud: ArrayLike, proprio: ArrayLike, salient_point: ArrayLike | None = None
    ) -> KeyposeAction:
        obs = _obs_from_proprio(proprio) | {ObsKey.POINT_CLOUD: np.asarray(point_cloud)}
        return self.client.act_keypose(obs, salient_point)


class RemoteDense:
    """``homer_policy.agent.DensePredictor`` answered by the client's current session.

    ``images`` arrive stacked as the agent stacks them, ``(len(cameras), H, W, 3)`` in the
    order of ``cameras`` (default: the server's, which ``AgentConfig.cameras`` must then be);
    each becomes the frame of its camera.
    """

    def __init__(self, client: PolicyClient, cameras: Sequence[str] | None = None) -> None:
        self.client = client
        self._cameras = tuple(cameras) if cameras is not None else None

    @property
    def cameras(self) -> tuple[str, ...]:
        if self._cameras is None:
            self._cameras = self.client.info().cameras
        return self._cameras

    def predict(self, images: ArrayLike, proprio: ArrayLike) -> DenseChunk:
        stacked = np.asarray(images)
        if stacked.ndim != 4 or stacked.shape[0] != len(self.cameras):
            raise ValueError(
                f"images: expected ({len(self.cameras)}, H, W, 3) for cameras {list(self.cameras)}, got shape {stacked.shape}"
            )
        obs = _obs_from_proprio(proprio) | {ObsKey.RGB: dict(zip(self.cameras, stacked))}
        return self.client.act_dense(obs)
