"""``homer.v1.PolicyService`` over a keypose policy and an optional dense policy.

``Reset`` starts a session (:mod:`.sessions`: the episode's diffusion noise stream, seeded by
``seed``); ``Act`` answers one decision in the mode the request names, as the in-process policy
would; concurrent ``Act`` calls of one kind run as one forward pass (:mod:`.batching`). Status
codes, batching and sessions as a client sees them: docs/services.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import grpc
import numpy as np
from homer.services.policy.batching import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH, Batcher, RecentSources
from homer.services.policy.requests import (
    check_act_sizes,
    images_from_frames,
    mode_from_request,
    point_cloud_from_request,
    pose_message,
    proprio_from_request,
    salient_point_from_request,
)
from homer.services.policy.sessions import DEFAULT_MAX_SESSIONS, Session, SessionStore, UnknownSessionError
from homer.services.server import translate_errors
from homer_client import wire
from homer_client.geometry import quat_from_rotvec
from homer_client.v1 import policy_pb2, policy_pb2_grpc
from homer_client.vocabulary import ControlForm, PolicyMode
from numpy.typing import NDArray

from homer_policy.agent import chunk_plan
from homer_policy.dense.policy import DensePolicy
from homer_policy.keypose.policy import KeyposePolicy

SERVICE_NAME = policy_pb2.DESCRIPTOR.services_by_name["PolicyService"].full_name
KeyposeItem = tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float64] | None]
DenseItem = tuple[NDArray[np.uint8], NDArray[np.float32], Any]  # images, proprio, generator


class PolicyServicer(policy_pb2_grpc.PolicyServiceServicer):
    """Serves ``Reset``, ``Act`` and ``GetInfo``.

    A keypose ``Act`` runs ``KeyposePolicy.predict_batch`` on the cloud (float32 N x 6, world
    frame), the proprioception and, for HoMeR-Cond, the salient point. A dense one runs
    ``DensePolicy.predict_batch`` on one frame per camera of the dense config with the session's
    generator, so session ``s`` reset with seed ``k`` draws the chunks of an in-process
    ``DensePolicy`` after ``reseed(k)``; it answers the first ``execute_steps`` actions as
    deltas (world-frame; base + arm policies: a ``base_delta`` and the arm's delta in the base
    frame), ``next_policy_mode`` as ``homer_policy.agent.chunk_plan`` executes them.
    ``inference_time_ms`` is the call's decoding, validation and forward pass, without the waits.
    """

    def __init__(
        self,
        keypose: KeyposePolicy,
        dense: DensePolicy | None = None,
        keypose_checkpoint: str = "",
        dense_checkpoint: str = "",
        max_sessions: int = DEFAULT_MAX_SESSIONS,
        max_batch: int = DEFAULT_MAX_BATCH,
        batch_wait_s: float = DEFAULT_BATCH_WAIT_MS / 1e3,
    ) -> None:
        if not isinstance(keypose, KeyposePolicy):
            raise ValueError(f"the keypose policy must be a KeyposePolicy, got {type(keypose).__name__}")
        if dense is not None and not isinstance(dense, DensePolicy):
            raise ValueError(f"the dense policy must be a DensePolicy or None, got {type(dense).__name__}")
        if dense is not None and dense.config.control != keypose.config.control:
            raise ValueError(
                f"the keypose policy is {keypose.config.control} and the dense one {dense.config.control}: "
                "serve checkpoints trained on one control form"
            )
        self.keypose = keypose
        self.dense = dense
        self.keypose_checkpoint = str(keypose_checkpoint)
        self.dense_checkpoint = str(dense_checkpoint) if dense is not None else ""
        make_generator: Callable[[int], Any] = dense.make_generator if dense is not None else (lambda seed: None)
        self.sessions = SessionStore(make_generator, max_sessions)
        self._recent = RecentSources()
        self.batchers: dict[str, Batcher] = {
            "keypose": Batcher("keypose", self._keypose_batch, max_batch, batch_wait_s, self._recent.active)
        }
        if dense is not None:
            self.batchers["dense"] = Batcher("dense", self._dense_batch, max_batch, batch_wait_s, self._recent.active)

    def close(self) -> None:
        """Stop the batch workers (a closed servicer answers no more decisions)."""
        for batcher in self.batchers.values():
            batcher.close()

    # -- Reset ---------------------------------------------------------------------------------
    @translate_errors
    def Reset(self, request: policy_pb2.ResetRequest, context: grpc.ServicerContext) -> policy_pb2.ResetResponse:
        wire.check_prompt(request.prompt)  # bounded like every string; the policies read no prompt
        session = self.sessions.reset(request.session_id, request.seed)
        self._recent.touch(session.session_id)
        return policy_pb2.ResetResponse(session_id=session.session_id)

    # -- Act -----------------------------------------------------------------------------------
    @translate_errors
    def Act(self, request: policy_pb2.ActRequest, context: grpc.ServicerContext) -> policy_pb2.ActResponse:
        check_act_sizes(request)
        mode = mode_from_request(request)
        if not request.session_id:
            raise ValueError("session_id: empty; call Reset first and send the session_id it returns")
        try:
            session = self.sessions.get(request.session_id)
        except UnknownSessionError as exc:
            context.abort(grpc.StatusCode.NOT_FOUND, str(exc))
        self._recent.touch(session.session_id)
        with session.lock:
            if request.sequence and request.sequence == session.last_sequence:
                return session.last_response  # a retry: answered already, the session stays put
            if request.sequence and request.sequence < session.last_sequence:
                raise ValueError(
                    f"sequence: {request.sequence} is older than the session's last answered call "
                    f"({session.last_sequence}); sequences count the session's Act calls from 1 after Reset"
                )
            if mode is PolicyMode.DENSE and self.dense is None:
                context.abort(
                    grpc.StatusCode.FAILED_PRECONDITION,
                    "dense mode: this server has no dense policy (start it with --dense CKPT_DIR or "
                    "--policy DIR holding DIR/dense)",
                )
            if not request.HasField("observation"):
                raise ValueError(f"observation: missing ({mode.value} mode needs one)")
            if mode is PolicyMode.KEYPOSE:
                response = self._act_keypose(request.observation, session)
            else:
                response = self._act_dense(request.observation, session)
            if request.sequence:
                session.last_sequence, session.last_response = int(request.sequence), response
        return response

    def _act_keypose(self, observation: policy_pb2.Observation, session: Session) -> policy_pb2.ActResponse:
        started = time.perf_counter()
        cloud = point_cloud_from_request(observation)
        proprio = proprio_from_request(observation.proprio)
        salient = salient_point_from_request(observation.salient_point_world)
        decoded = time.perf_counter()
        done = self.batchers["keypose"].submit(
            (cloud, proprio, salient), key=self.keypose.points_used(len(cloud)), source=session.session_id
        )
        answered = time.perf_counter()
        prediction = done.value
        response = policy_pb2.ActResponse(
            policy_mode=policy_pb2.MODE_KEYPOSE,
            target_pose_world=pose_message(prediction.position, prediction.quaternion, "target_pose_world"),
            gripper=float(prediction.gripper),
            next_policy_mode=wire.policy_mode_to_proto(PolicyMode.from_label(prediction.next_mode)),
        )
        response.inference_time_ms = 1e3 * ((decoded - started) + done.compute_s + (time.perf_counter() - answered))
        return response

    def _act_dense(self, observation: policy_pb2.Observation, session: Session) -> policy_pb2.ActResponse:
        assert self.dense is not None
        started = time.perf_counter()
        images = images_from_frames(observation, self.dense.config.cameras)
        proprio = proprio_from_request(observation.proprio)
        decoded = time.perf_counter()
        done = self.batchers["dense"].submit(
            (images, proprio, session.generator), key=images.shape[1:3], source=session.session_id
        )
        answered = time.perf_counter()
        prediction = done.value
        steps = self.dense.config.execute_steps
        response = policy_pb2.ActResponse(policy_mode=policy_pb2.MODE_DENSE)
        modes = [PolicyMode.from_label(label) for label in prediction.modes[:steps]]
        base_width = 3 if self.dense.config.control == ControlForm.BASE_ARM else 0  # base dx, dy, dtheta first
        for index, (action, mode) in enumerate(zip(prediction.actions[:steps], modes)):
            arm = np.asarray(action[base_width:], np.float64)
            response.chunk.add(
                delta=pose_message(arm[:3], quat_from_rotvec(arm[3:6]), f"chunk[{index}].delta"),
                gripper=float(arm[6]),
                next_policy_mode=wire.policy_mode_to_proto(mode),
                base_delta=[float(v) for v in action[:base_width]],
            )
        _, next_mode = chunk_plan(modes, steps)
        response.next_policy_mode = wire.policy_mode_to_proto(next_mode)
        response.inference_time_ms = 1e3 * ((decoded - started) + done.compute_s + (time.perf_counter() - answered))
        return response

    def _keypose_batch(self, items: list[KeyposeItem]) -> list[Any]:
        clouds, proprios, salients = zip(*items)
        return self.keypose.predict_batch(clouds, proprios, salients)

    def _dense_batch(self, items: list[DenseItem]) -> list[Any]:
        assert self.dense is not None
        images, proprios, generators = zip(*items)
        return self.dense.predict_batch(images, proprios, generators)

    # -- GetInfo -------------------------------------------------------------------------------
    @translate_errors
    def GetInfo(self, request: policy_pb2.PolicyInfoRequest, context: grpc.ServicerContext) -> policy_pb2.PolicyInfo:
        keypose_config = self.keypose.config
        info = policy_pb2.PolicyInfo(
            keypose_checkpoint=self.keypose_checkpoint,
            keypose_preset=self.keypose.preset,
            conditioned=bool(keypose_config.conditioned),
            num_points=int(keypose_config.num_points),
            control=wire.control_form_to_proto(keypose_config.control),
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
    """The ``(add_fn, servicer)`` pair ``homer.services.server.build_server`` takes."""
    return policy_pb2_grpc.add_PolicyServiceServicer_to_server, servicer
