"""The three services seen from the robot side, bundled for ``homer eval --remote``.

``RemoteStack.connect(RemoteConfig)`` opens and checks the WBC, policy and (for a salient point)
keypoint clients and offers the hooks the in-process evaluation uses. Light imports (numpy, grpcio,
protobuf): this runs on the robot's laptop. Retries, lost sessions, image formats: docs/services.md.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import grpc
import numpy as np
from homer_client.channel import is_loopback, token_or_env
from homer_client.keypoints import KeypointClient, first_point_world, observation_frames
from homer_client.policy import PolicyClient, RemoteDense, RemoteKeypose
from homer_client.vocabulary import ControlForm
from homer_client.wbc import PendingSolve, WbcClient
from numpy.typing import NDArray

from homer.config_cli import option


@dataclass(frozen=True)
class ServiceAddresses:
    """services"""

    wbc: str = field(default="127.0.0.1:50051", metadata=option(metavar="ADDR"))
    """WBC service address"""
    policy_server: str = field(default="127.0.0.1:50053", metadata=option(metavar="ADDR"))
    """policy server address"""
    keypoints: str = field(default="127.0.0.1:50052", metadata=option(metavar="ADDR"))
    """keypoint server address"""
    keypoint_server_backend: str = field(default="", metadata=option(metavar="NAME"))
    """backend the keypoint server uses ('': its default)"""
    token: str | None = field(default=None, metadata=option(metavar="TOKEN"))
    """shared-secret token for the services (or HOMER_TOKEN)"""
    timeout_s: float = field(default=10.0, metadata=option(metavar="S"))
    """deadline of each call attempt, s"""
    image_format: Literal["auto", "png", "raw", "jpeg"] = field(default="auto", metadata=option(metavar="FMT"))
    """frame encoding: png, raw, jpeg; auto: raw on loopback"""
    tls_ca: Path | None = field(default=None, metadata=option(metavar="PEM"))
    """root certificate to verify the services with (turns TLS on)"""

    def channel_options(self) -> dict[str, Any]:
        """What every client of these services opens its channel with (:func:`channel_options`)."""
        return channel_options(self.token, self.tls_ca)


def channel_options(token: str | None, tls_ca: Path | None) -> dict[str, Any]:
    """A client's ``token`` (``--token``, else ``HOMER_TOKEN``) and ``tls_ca_path``; a ``--tls-ca`` that is
    not a file is refused by name."""
    if tls_ca is not None and not Path(tls_ca).is_file():
        raise ValueError(f"--tls-ca {tls_ca}: no such file (a PEM root certificate)")
    return {"token": token_or_env(token), "tls_ca_path": tls_ca}


@dataclass(frozen=True)
class RemoteConfig(ServiceAddresses):
    """remote evaluation through the services"""

    remote: bool = False
    """use the WBC, policy and keypoint servers"""
    retry_deadline_s: float = field(default=10.0, metadata=option(metavar="S"))
    """retry a service that is down this long, s"""
    solve_ahead: bool = True
    """send the next Solve as soon as its target is known (same answers)"""
    lost_session: Literal["reset", "raise"] = field(default="reset", metadata=option(metavar="ACTION"))
    """policy server lost the session: reset it, or raise"""


def image_format_for(address: str, requested: str) -> str:
    """``requested`` (``png``, ``raw``, ``jpeg``), or for ``auto``: ``raw`` on loopback, else ``png``."""
    if requested == "auto":
        return "raw" if is_loopback(address) else "png"
    return requested


class RemoteController:
    """``WholeBodyController.solve`` over gRPC, for ``HomerEnv(wbc_factory=...)``.

    Solving ahead: the simulator starts each IK solve from the previous joint command, so once
    a solve has answered, the next one is known whenever the next end-effector target is --
    ``upcoming_target(measured_pose)`` (the agent's
    :meth:`~homer_policy.agent.HybridAgent.upcoming_target`). Inside a dense chunk it is known
    at once: that solve is sent (``WbcClient.solve_ahead``) as soon as the current one answers
    and runs on the WBC server while this side steps the physics and renders. On a keypose's
    way it is known once the physics has stepped (``after_physics``, which ``HomerEnv`` calls
    with the measured end-effector pose): it is sent then, while the cameras render. The next
    ``solve`` whose start joints, target and mode are exactly the ones sent takes its answer,
    any other drops it and calls as usual. The answers are the ones a call at that moment
    would get: the same request to a stateless service.
    """

    def __init__(
        self, client: WbcClient, dt: float, upcoming_target: Callable[[NDArray | None], NDArray | None] | None = None
    ) -> None:
        self.client = client
        self.dt = dt
        self.upcoming_target = upcoming_target
        self._ahead: tuple[tuple[bytes, bytes, str], PendingSolve] | None = None
        self._last: tuple[NDArray, str] | None = None  # the last answer's joint command and its mode
        self.solved_ahead = 0  # solves answered by a call sent ahead (for benchmarks and tests)

    def solve(self, q: NDArray, target_pose: tuple[NDArray, NDArray], mode: str = "whole_body") -> Any:
        position, quaternion = target_pose
        key = _solve_key(
            q, np.concatenate([np.asarray(position, np.float64), np.asarray(quaternion, np.float64)]), mode
        )
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == key:
            result = ahead[1].result()
            self.solved_ahead += 1
        else:
            if ahead is not None:
                ahead[1].cancel()
            result = self.client.solve(q, position, quaternion, mode)
        self._last = (np.asarray(result.q_command, np.float64), mode)
        self._send_next(None)
        return result

    def after_physics(self, ee_pose_world: NDArray) -> None:
        """The physics has stepped to ``ee_pose_world``: send the next solve if that fixes its target."""
        if self._ahead is None:
            self._send_next(ee_pose_world)

    def _send_next(self, measured_pose: NDArray | None) -> None:
        if self.upcoming_target is None or self._last is None:
            return
        target = self.upcoming_target(measured_pose)
        if target is None:
            return
        q_command, mode = self._last
        target = np.asarray(target, np.float64)
        pending = self.client.solve_ahead(q_command, target[:3], target[3:], mode)
        self._ahead = (_solve_key(q_command, target, mode), pending)

    def close(self) -> None:
        """Drop a solve sent ahead that no step will use."""
        if self._ahead is not None:
            self._ahead[1].cancel()
            self._ahead = None


def _solve_key(q: NDArray, target_world: NDArray, mode: str) -> tuple[bytes, bytes, str]:
    """Exact identity of a solve request (bit-equal start joints and target, same mode)."""
    return np.asarray(q, np.float64).tobytes(), np.asarray(target_world, np.float64).tobytes(), mode


@dataclass
class RemoteStack:
    wbc: WbcClient
    policy: PolicyClient
    keypoints: KeypointClient | None
    keypoint_backend: str = ""
    image_format: str = "png"  # how locate() sends frames (the policy client has its own)
    upcoming_target: Callable[[NDArray | None], NDArray | None] | None = None  # see solve_ahead_with
    controller: RemoteController | None = None  # the WBC controller of the current scene

    @classmethod
    def connect(
        cls,
        config: RemoteConfig,
        keypoints: bool = True,
        interceptors: Sequence[grpc.UnaryUnaryClientInterceptor] = (),
    ) -> RemoteStack:
        """Clients of the services ``config`` names, checked by a first call each; the keypoint
        server only with ``keypoints`` (the evaluation asks it for salient points).

        ``interceptors`` (for example a ``homer_client.channel.CallStats``) see every call of every client.
        """
        common = {
            **config.channel_options(),
            "timeout_s": float(config.timeout_s),
            "retry_deadline_s": float(config.retry_deadline_s),
            "interceptors": interceptors,
        }
        wbc = WbcClient(config.wbc, **common)
        policy = PolicyClient(
            config.policy_server,
            image_format=image_format_for(config.policy_server, config.image_format),
            on_lost_session=config.lost_session,
            **common,
        )
        keypoint_client = KeypointClient(config.keypoints, **common) if keypoints else None
        keypoint_format = image_format_for(config.keypoints, config.image_format)
        stack = cls(wbc, policy, keypoint_client, config.keypoint_server_backend, keypoint_format)
        try:
            stack._info = policy.info()
            stack._wbc_info = wbc.info()
        except BaseException:
            stack.close()
            raise
        return stack

    # -- what the evaluation loop needs -----------------------------------------------------
    def wbc_factory(self, model: Any, wbc_config: Any) -> RemoteController:
        del model  # the service holds its own copy of the robot model
        if abs(self._wbc_info.dt - wbc_config.dt) > 1e-9:
            raise ValueError(f"the WBC service steps {self._wbc_info.dt} s, the simulator {wbc_config.dt} s")
        if self.controller is not None:
            self.controller.close()
        self.controller = RemoteController(self.wbc, self._wbc_info.dt, self._upcoming_target)
        return self.controller

    def solve_ahead_with(self, upcoming_target: Callable[[NDArray | None], NDArray | None] | None) -> None:
        """Let the WBC controller send each next ``Solve`` early when ``upcoming_target(measured_pose)``
        knows its target (``HybridAgent.upcoming_target``; see :class:`RemoteController`); None stops it."""
        self.upcoming_target = upcoming_target

    def _upcoming_target(self, measured_pose: NDArray | None) -> NDArray | None:
        return self.upcoming_target(measured_pose) if self.upcoming_target is not None else None

    @property
    def keypose(self) -> RemoteKeypose:
        return RemoteKeypose(self.policy)

    @property
    def dense(self) -> RemoteDense | None:
        return RemoteDense(self.policy) if self._info.dense_checkpoint else None

    @property
    def conditioned(self) -> bool:
        return bool(self._info.conditioned)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._info.cameras) or ("base1", "base2", "wrist")

    @property
    def control(self) -> ControlForm:
        """How the served policies' actions move the robot (whole-body, or base + arm: ``DecoupledAgent``)."""
        return self._info.control

    @property
    def execute_steps(self) -> int:
        """Dense actions the server returns per chunk (its dense checkpoint's ``execute_steps``)."""
        return int(self._info.chunk_execute_steps) or 8

    def reset(self, prompt: str, seed: int) -> None:
        self.policy.reset(prompt=prompt, seed=seed)

    def locate(self, prompt: str, obs: dict) -> NDArray[np.float64] | None:
        if self.keypoints is None:
            raise RuntimeError("no keypoint server connected (needed for --salient-point keypoints)")
        result = self.keypoints.locate(
            prompt, observation_frames(obs), backend=self.keypoint_backend, image_format=self.image_format
        )
        return first_point_world(result.points)

    def close(self) -> None:
        if self.controller is not None:
            self.controller.close()
        for client in (self.wbc, self.policy, self.keypoints):
            if client is not None:
                client.close()
