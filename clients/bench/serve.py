"""``homer bench serve``: what the gRPC services cost over loopback, per call and per control step.

Starts the three real servers with ``--policy DIR``'s checkpoints (by default tiny random ones: the
numbers are about the plumbing), times ``Locate``, ``Act`` and ``Solve``, runs the same episodes
in-process and ``--remote``, and with ``--clients N`` several robots against one policy server.
Prints one JSON object; its fields: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig
from homer.clients.remote import RemoteConfig, RemoteStack, image_format_for
from homer.services.launcher import ServiceFailed, launch_services
from homer.services.policy.batching import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH
from homer.services.wbc.server import controller_factory
from homer_client import wire
from homer_client.channel import CallStats, open_channel
from homer_client.keypoints import KeypointClient, build_request
from homer_client.policy import PolicyClient, observation_message
from homer_client.v1 import keypoint_pb2_grpc, policy_pb2, policy_pb2_grpc, wbc_pb2, wbc_pb2_grpc
from homer_client.vocabulary import ObsKey
from homer_client.wbc import WbcClient

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.pretrained import DEFAULT_POLICY_DIR
from homer_wbc.robot_model import load_robot_model

GOAL_ADDED_MS = 3.0
PACED_GAP_S = 0.03  # about the rest of a simulated control step on a CPU (physics, rendering, cloud)
BENCH_CAMERAS: tuple[str, ...] = ("base1", "base2", "wrist")


@dataclass(frozen=True)
class ConcurrentConfig:
    """several robots against one policy server (concurrent_clients)"""

    clients: int = field(default=0, metadata=option(metavar="N"))
    """concurrent clients; 0 skips the section"""
    clients_only: bool = False
    """measure only the concurrent_clients section"""
    client_requests: int = field(default=16, metadata=option(metavar="N"))
    """timed Act calls per client, kind and server"""
    client_rounds: int = field(default=4, metadata=option(metavar="N"))
    """rounds the two servers' series alternate in"""
    max_batch: int = field(default=DEFAULT_MAX_BATCH, metadata=option(metavar="N"))
    """the batching server's --max-batch"""
    batch_wait_ms: float = field(default=DEFAULT_BATCH_WAIT_MS, metadata=option(metavar="MS"))
    """the batching server's --batch-wait-ms"""
    server_threads: int = field(default=1, metadata=option(metavar="N"))
    """torch threads of both policy servers"""


@dataclass(frozen=True)
class ServeBenchConfig:
    """What ``homer bench serve`` measures."""

    requests: int = field(default=50, metadata=option(metavar="N"))
    """timed calls per RPC kind and format"""
    warmup: int = field(default=5, metadata=option(metavar="N"))
    """untimed calls before each timed series"""
    episodes: int = field(default=2, metadata=option(metavar="N"))
    """episodes (seeds) of the control loop"""
    # 60: with the tiny checkpoints a keypose runs its 40-step budget, so a dense chunk and a
    # second keypose decision come after step 40
    max_steps: int = field(default=60, metadata=option(metavar="N"))
    """control steps per episode at most"""
    rounds: int = field(default=3, metadata=option(metavar="N"))
    """times each episode runs in each mode"""
    task: str = field(default="cube", metadata=option(metavar="TASK"))
    """simulated task of the control loop"""
    seed_start: int = field(default=100000, metadata=option(metavar="SEED"))
    """first episode seed"""
    policy: Path | None = field(default=None, metadata=option(metavar="DIR"))
    """run folder with keypose/ and dense/ (default: tiny random ones)"""
    image_format: Literal["auto", "png", "jpeg", "raw"] = field(default="auto", metadata=option(metavar="FMT"))
    """frame encoding; auto: what homer eval --remote sends"""
    solve_ahead: bool = True
    """the remote loop sends each next Solve early, as homer eval does"""
    skip_loop: bool = False
    """only the per-call measurements"""
    concurrent: ConcurrentConfig = field(default_factory=ConcurrentConfig)


def register_bench(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="gRPC services: per-call latency (transport vs compute) and remote vs in-process control loop",
        description="Time the three services over loopback: per call (transport against compute) and per "
        "control step (remote against in-process); prints one JSON object.",
        usage="homer bench serve [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, ServeBenchConfig)
    parser.set_defaults(func=lambda args: run(config_from_args(ServeBenchConfig, args)))


# --------------------------------------------------------------------------- statistics


def _stats_ms(values_ms: list[float]) -> dict[str, float]:
    ms = np.asarray(values_ms, dtype=np.float64)
    return {
        "p50": round(float(np.percentile(ms, 50)), 4),
        "p95": round(float(np.percentile(ms, 95)), 4),
        "n": int(ms.size),
    }


def _timed_once(fn: Callable[[], Any]) -> tuple[float, Any]:
    started = time.perf_counter()
    result = fn()
    return (time.perf_counter() - started) * 1e3, result


def _timed(fn: Callable[[], Any], repeats: int, warmup: int) -> list[float]:
    """Milliseconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    return [_timed_once(fn)[0] for _ in range(repeats)]


def _series(
    client_call: Callable[[], Any],
    encode: Callable[[], Any],
    round_trip: Callable[[], Any],
    server_ms: Callable[[Any], float],
    repeats: int,
    warmup: int,
) -> dict[str, Any]:
    """The measurements of one RPC kind (docs/benchmarks.md).

    The three timings are interleaved (one of each per iteration), so that the load of a busy
    machine affects them alike and their differences stay meaningful.
    """
    for _ in range(warmup):
        client_call(), encode(), round_trip()
    call_ms, encode_ms, rtt_ms, compute_ms = [], [], [], []
    request = None
    for _ in range(repeats):
        call_ms.append(_timed_once(client_call)[0])
        elapsed_ms, request = _timed_once(encode)
        encode_ms.append(elapsed_ms)
        elapsed_ms, reply = _timed_once(round_trip)
        rtt_ms.append(elapsed_ms)
        compute_ms.append(server_ms(reply))
    transport_ms = [rtt - compute for rtt, compute in zip(rtt_ms, compute_ms)]
    out = {
        "request_bytes": int(request.ByteSize()),
        "client_call_ms": _stats_ms(call_ms),
        "encode_ms": _stats_ms(encode_ms),
        "round_trip_ms": _stats_ms(rtt_ms),
        "compute_ms": _stats_ms(compute_ms),
        "transport_ms": _stats_ms(transport_ms),
    }
    rtt_p50 = out["round_trip_ms"]["p50"]
    out["transport_share"] = round(out["transport_ms"]["p50"] / rtt_p50, 4) if rtt_p50 > 0 else None
    out["client_decode_ms_p50"] = round(out["client_call_ms"]["p50"] - out["encode_ms"]["p50"] - rtt_p50, 4)
    return out


# --------------------------------------------------------------------------- per-call measurements


def _scene_observation(task: str, seed: int) -> dict[str, Any]:
    """One observation of a real scene (3 cameras of 128x128 RGB-D, a 1024-point cloud)."""
    from homer.clients.sim.env import EnvConfig, HomerEnv  # the simulator (MuJoCo rendering): where it runs

    with HomerEnv(task, EnvConfig(image_size=(128, 128))) as env:
        obs = env.reset(seed)
        obs["prompt"] = env.task.prompt()
        obs["target_point_world"] = np.asarray(env.task.target_point_world(env.model, env.data), dtype=np.float64)
    return obs


def measure_rpcs(
    addresses: dict[str, str], obs: dict[str, Any], image_format: str, repeats: int, warmup: int
) -> dict[str, Any]:
    """The ``reference``, ``rpc`` and ``image_formats`` sections (docs/benchmarks.md)."""
    channels = {name: open_channel(address) for name, address in addresses.items()}
    wbc = WbcClient(addresses["wbc"])
    keypoints = KeypointClient(addresses["keypoints"])
    policies = {fmt: PolicyClient(addresses["policy"], image_format=fmt) for fmt in ("png", "raw", "jpeg")}
    try:
        health = health_pb2_grpc.HealthStub(channels["wbc"])
        check = health_pb2.HealthCheckRequest(service="")
        reference_ms = _timed(lambda: health.Check(check, timeout=10), repeats, warmup)
        reference = {"health_check_ms": _stats_ms(reference_ms)}

        # Solve: toward a target 5 cm in front of the current end effector.
        q = np.asarray(obs["q"], dtype=np.float64)
        ee = np.asarray(obs[ObsKey.EE_POSE_WORLD], dtype=np.float64)
        position, quaternion = ee[:3] + np.array([0.05, 0.0, 0.0]), ee[3:]
        wbc_stub = wbc_pb2_grpc.WholeBodyControllerStub(channels["wbc"])

        def solve_request() -> wbc_pb2.SolveRequest:
            return wbc_pb2.SolveRequest(
                q=q.tolist(),
                target=wire.pose_to_proto(position, quaternion, "target", normalize=False),
                control_mode=wbc_pb2.CONTROL_MODE_WHOLE_BODY,
            )

        prepared_solve = solve_request()
        solve = _series(
            lambda: wbc.solve(q, position, quaternion),
            solve_request,
            lambda: wbc_stub.Solve(prepared_solve, timeout=10),
            lambda reply: reply.solve_time_ms,
            repeats,
            warmup,
        )
        solve["paced"] = _paced_solve(wbc, q, position, quaternion, repeats)

        # Locate: the three cameras, colour backend.
        frames = [
            {
                "name": cam,
                "rgb": obs["rgb"][cam],
                "depth": obs["depth"][cam],
                "intrinsics": obs["intrinsics"][cam],
                "world_from_camera": obs["world_from_camera"][cam],
            }
            for cam in BENCH_CAMERAS
        ]
        keypoint_stub = keypoint_pb2_grpc.KeypointServiceStub(channels["keypoints"])

        def locate_series(fmt: str) -> dict[str, Any]:
            prepared = build_request(obs["prompt"], frames, backend="color", image_format=fmt)
            return _series(
                lambda: keypoints.locate(obs["prompt"], frames, backend="color", image_format=fmt),
                lambda: build_request(obs["prompt"], frames, backend="color", image_format=fmt),
                lambda: keypoint_stub.Locate(prepared, timeout=30),
                lambda reply: reply.inference_time_ms,
                repeats,
                warmup,
            )

        # Act: one session per format; modes asked for explicitly.
        policy_stub = policy_pb2_grpc.PolicyServiceStub(channels["policy"])
        info = policies["png"].info()
        for client in policies.values():
            client.reset(prompt=obs["prompt"], seed=0)
        salient = obs["target_point_world"] if info.conditioned else None

        def keypose_request() -> policy_pb2.ActRequest:
            observation = observation_message(obs, point_cloud=True, salient_point=salient)
            return policy_pb2.ActRequest(
                session_id=policies[image_format].session_id,
                observation=observation,
                policy_mode=policy_pb2.MODE_KEYPOSE,
            )

        prepared_keypose = keypose_request()
        keypose = _series(
            lambda: policies[image_format].act_keypose(obs, salient),
            keypose_request,
            lambda: policy_stub.Act(prepared_keypose, timeout=30),
            lambda reply: reply.inference_time_ms,
            repeats,
            warmup,
        )
        keypose["points"] = int(np.asarray(obs["point_cloud"]).shape[0])

        def dense_series(fmt: str) -> dict[str, Any] | None:
            if not info.has_dense:
                return None
            client = policies[fmt]

            def request() -> policy_pb2.ActRequest:
                observation = observation_message(obs, cameras=info.cameras, image_format=fmt)
                return policy_pb2.ActRequest(
                    session_id=client.session_id, observation=observation, policy_mode=policy_pb2.MODE_DENSE
                )

            prepared = request()
            out = _series(
                lambda: client.act_dense(obs),
                request,
                lambda: policy_stub.Act(prepared, timeout=30),
                lambda reply: reply.inference_time_ms,
                repeats,
                warmup,
            )
            out["frames"] = len(info.cameras)
            return out

        rpc: dict[str, Any] = {
            "Locate": locate_series(image_format) | {"frames": len(frames), "backend": "color"},
            "Act_keypose": keypose,
            "Act_dense": dense_series(image_format),
            "Solve": solve,
        }
        reference_p50 = reference["health_check_ms"]["p50"]
        for entry in rpc.values():
            if entry is not None:
                entry["round_trip_ratio_to_health_check"] = round(entry["round_trip_ms"]["p50"] / reference_p50, 3)

        def brief(entry: dict[str, Any] | None) -> dict[str, Any] | None:
            if entry is None:
                return None
            return {
                "request_bytes": entry["request_bytes"],
                "encode_ms_p50": entry["encode_ms"]["p50"],
                "round_trip_ms_p50": entry["round_trip_ms"]["p50"],
                "compute_ms_p50": entry["compute_ms"]["p50"],
                "client_call_ms_p50": entry["client_call_ms"]["p50"],
            }

        formats: dict[str, Any] = {"Act_dense": {}, "Locate": {}}
        for fmt in ("png", "raw", "jpeg"):
            formats["Act_dense"][fmt] = brief(rpc["Act_dense"] if fmt == image_format else dense_series(fmt))
            formats["Locate"][fmt] = brief(rpc["Locate"] if fmt == image_format else locate_series(fmt))
        return {
            "reference": reference,
            "rpc": rpc,
            "image_formats": formats,
            "policy_info": {
                "cameras": list(info.cameras),
                "conditioned": info.conditioned,
                "keypose_preset": info.keypose_preset,
                "dense_preset": info.dense_preset,
            },
        }
    finally:
        wbc.close()
        keypoints.close()
        for client in policies.values():
            client.close()
        for channel in channels.values():
            channel.close()


def _paced_solve(wbc: Any, q: np.ndarray, position: np.ndarray, quaternion: np.ndarray, repeats: int) -> dict[str, Any]:
    """``Solve`` as the control loop calls it: one call, then ``PACED_GAP_S`` of other work (here
    a sleep), so that the server's threads have gone idle before each call; the in-process
    controller on the same requests, paced the same way, is the reference."""
    controller = controller_factory(load_robot_model())()
    remote_ms, server_ms, local_ms = [], [], []
    for _ in range(repeats):
        time.sleep(PACED_GAP_S)
        elapsed_ms, solution = _timed_once(lambda: wbc.solve(q, position, quaternion))
        remote_ms.append(elapsed_ms)
        server_ms.append(solution.solve_time_ms)
        time.sleep(PACED_GAP_S)
        local_ms.append(_timed_once(lambda: controller.solve(q, (position, quaternion), mode="whole_body"))[0])
    added = [remote - local for remote, local in zip(remote_ms, local_ms)]
    return {
        "gap_ms": PACED_GAP_S * 1e3,
        "client_call_ms": _stats_ms(remote_ms),
        "compute_ms": _stats_ms(server_ms),
        "in_process_solve_ms": _stats_ms(local_ms),
        "added_ms": _stats_ms(added),
    }


# --------------------------------------------------------------------------- the control loop


def loop_config(config: ServeBenchConfig, seed: int, policy_dir: str, addresses: dict[str, str] | None) -> EvalConfig:
    """One control-loop episode as ``homer eval`` runs it: in-process on ``policy_dir``, or
    through the servers at ``addresses`` (their checkpoints)."""
    episode = EvalConfig(task=config.task, episodes=1, max_steps=config.max_steps, seed_start=seed)
    if addresses is None:
        return replace(episode, policy=Path(policy_dir))
    remote = RemoteConfig(
        remote=True,
        wbc=addresses["wbc"],
        policy_server=addresses["policy"],
        keypoints=addresses["keypoints"],
        keypoint_server_backend="color",
        image_format=config.image_format,
        solve_ahead=config.solve_ahead,
    )
    return replace(episode, remote=remote)


def _episode_key(result: Any) -> tuple:
    return (result.seed, result.steps, result.success, result.decisions, tuple(np.round(result.final_ee_pose_world, 9)))


def measure_control_loop(addresses: dict[str, str], policy_dir: str, config: ServeBenchConfig) -> dict[str, Any]:
    """The ``control_loop`` section (docs/benchmarks.md).

    Each episode runs in-process and remote back to back (the order flips every round), and the
    added time is the median over these pairs of (remote - in-process) ms per step: the two
    runs of a pair are the same episode (same seed, same decisions) at nearly the same moment,
    which cancels most of a busy machine's drift.
    """
    import torch  # the policy extra, for the in-process episodes

    torch.set_num_threads(1)  # as the policy server runs (--threads 1): a like-for-like comparison
    stats = CallStats()
    client_s: dict[str, float] = {}
    controllers: list[Any] = []
    seeds = [config.seed_start + i for i in range(config.episodes)]
    per_step_ms: dict[str, list[float]] = {"in_process": [], "remote": []}
    totals = {"in_process": [0.0, 0], "remote": [0.0, 0]}  # wall s, steps
    pairs_ms: list[float] = []
    same_results = True

    def episode(mode: str, seed: int) -> Any:
        if mode == "in_process":
            return evaluate(loop_config(config, seed, policy_dir, None))[0].results[0]
        remote_config = loop_config(config, seed, policy_dir, addresses)
        # its GetInfo calls are not counted below
        stack = RemoteStack.connect(remote_config.remote, interceptors=[stats])
        _time_client_calls(stack, client_s, controllers)
        try:
            return evaluate(remote_config, remote=stack)[0].results[0]
        finally:
            stack.close()

    for round_index in range(config.rounds):
        for seed in seeds:
            order = ("in_process", "remote") if round_index % 2 == 0 else ("remote", "in_process")
            results = {mode: episode(mode, seed) for mode in order}
            for mode, result in results.items():
                per_step_ms[mode].append(1e3 * result.wall_s / max(1, result.steps))
                totals[mode][0] += result.wall_s
                totals[mode][1] += result.steps
            pairs_ms.append(per_step_ms["remote"][-1] - per_step_ms["in_process"][-1])
            same_results &= _episode_key(results["in_process"]) == _episode_key(results["remote"])
    in_process_ms = 1e3 * totals["in_process"][0] / max(1, totals["in_process"][1])
    remote_ms = 1e3 * totals["remote"][0] / max(1, totals["remote"][1])
    added_ms = float(np.median(pairs_ms))
    steps = max(1, int(totals["remote"][1]))
    methods = {"Solve": "/Solve", "Act": "/Act", "Locate": "/Locate", "Reset": "/Reset"}
    per_step = {name: round(stats.count(suffix) / steps, 4) for name, suffix in methods.items()}
    per_step["total"] = round(sum(stats.count(suffix) for suffix in methods.values()) / steps, 4)
    rtt_ms = {name: round(1e3 * stats.total_seconds(suffix) / steps, 4) for name, suffix in methods.items()}
    compute_ms = {name: round(1e3 * stats.server_total_seconds(suffix) / steps, 4) for name, suffix in methods.items()}
    rest_ms = {name: round(rtt_ms[name] - compute_ms[name], 4) for name in methods}
    client_ms = {name: round(1e3 * client_s.get(name, 0.0) / steps, 4) for name in methods}
    estimated_added_ms = sum(client_ms.values()) - sum(compute_ms.values())
    return {
        "task": config.task,
        "seeds": seeds,
        "max_steps": config.max_steps,
        "rounds": config.rounds,
        "image_format": image_format_for(addresses["policy"], config.image_format),
        "solve_ahead": bool(config.solve_ahead),
        "steps": {mode: int(total[1]) for mode, total in totals.items()},
        "episode_ms_per_step": {mode: [round(v, 2) for v in values] for mode, values in per_step_ms.items()},
        "in_process_ms_per_step": round(in_process_ms, 3),
        "remote_ms_per_step": round(remote_ms, 3),
        "added_ms_per_step": round(added_ms, 3),
        "added_ms_per_step_pairs": [round(v, 2) for v in pairs_ms],
        "ratio_remote_to_in_process": round(remote_ms / in_process_ms, 4) if in_process_ms > 0 else None,
        "goal_added_ms": GOAL_ADDED_MS,
        "goal_met": bool(added_ms <= GOAL_ADDED_MS),
        "same_results": bool(same_results),
        "rpcs_per_step": per_step,
        "solved_ahead_per_step": round(sum(c.solved_ahead for c in controllers) / steps, 4),
        "call_ms_per_step": rtt_ms | {"total": round(sum(rtt_ms.values()), 4)},
        "server_compute_ms_per_step": compute_ms | {"total": round(sum(compute_ms.values()), 4)},
        "transport_and_handling_ms_per_step": rest_ms | {"total": round(sum(rest_ms.values()), 4)},
        "client_side_ms_per_step": client_ms | {"total": round(sum(client_ms.values()), 4)},
        "estimated_added_ms_per_step": round(estimated_added_ms, 4),
        "goal_met_by_estimate": bool(estimated_added_ms <= GOAL_ADDED_MS),
    }


def _time_client_calls(stack: Any, seconds: dict[str, float], controllers: list[Any]) -> None:
    """Sum into ``seconds[method]`` the time of each client call of ``stack`` as the loop makes it
    (message building, the call with its retries, the reply to numpy): the WBC controllers'
    ``solve`` (appended to ``controllers`` as the environment builds them), the policy client's
    ``act`` (keypose and dense decisions) and ``reset``, the keypoint client's ``locate``."""

    def timed(owner: Any, attribute: str, method: str) -> None:
        call = getattr(owner, attribute)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            started = time.perf_counter()
            try:
                return call(*args, **kwargs)
            finally:
                seconds[method] = seconds.get(method, 0.0) + time.perf_counter() - started

        setattr(owner, attribute, wrapper)  # an attribute of this instance only

    factory = stack.wbc_factory

    def timed_factory(model: Any, wbc_config: Any) -> Any:
        controller = factory(model, wbc_config)
        timed(controller, "solve", "Solve")  # what a step pays: a call, or waiting for one sent ahead
        controllers.append(controller)
        return controller

    stack.wbc_factory = timed_factory
    timed(stack.policy, "act", "Act")
    timed(stack.policy, "reset", "Reset")
    if stack.keypoints is not None:
        timed(stack.keypoints, "locate", "Locate")


# --------------------------------------------------------------------------- the command


def _per_call_and_loop(
    policy_dir: str, policy_label: str, obs: dict[str, Any], config: ServeBenchConfig
) -> dict[str, Any]:
    """The ``reference``, ``rpc``, ``image_formats`` and ``control_loop`` sections, on the three servers."""
    with launch_services(
        ["--policy", policy_dir, "--threads", "1"], keypoint_arguments=("--backend", "color")
    ) as services:
        addresses = {name: services.address(name) for name in ("wbc", "keypoints", "policy")}
        image_format = image_format_for(addresses["policy"], config.image_format)
        out: dict[str, Any] = {
            "policy": policy_label,
            "requests": config.requests,
            "image_format": image_format + (" (auto)" if config.image_format == "auto" else ""),
        }
        out |= measure_rpcs(addresses, obs, image_format, config.requests, config.warmup)
        if not config.skip_loop:
            out["control_loop"] = measure_control_loop(addresses, policy_dir, config)
    return out


def _config_error(config: ServeBenchConfig) -> str | None:
    """What is wrong with ``config``, if anything."""
    concurrent = config.concurrent
    counts = {
        "requests": config.requests,
        "episodes": config.episodes,
        "max_steps": config.max_steps,
        "rounds": config.rounds,
        "client_requests": concurrent.client_requests,
        "client_rounds": concurrent.client_rounds,
        "max_batch": concurrent.max_batch,
        "server_threads": concurrent.server_threads,
    }
    for name, value in counts.items():
        if value < 1:
            return f"--{name.replace('_', '-')} must be >= 1"
    if config.warmup < 0 or concurrent.clients < 0 or not 0 <= concurrent.batch_wait_ms <= 1000:
        return "--warmup and --clients must be >= 0, --batch-wait-ms in [0, 1000]"
    if concurrent.clients_only and concurrent.clients < 1:
        return "--clients-only needs --clients N (N >= 1)"
    return None


def run(config: ServeBenchConfig) -> int:
    error = _config_error(config)
    if error is not None:
        print(f"homer bench serve: {error}", file=sys.stderr)
        return 2
    concurrent = config.concurrent
    with tempfile.TemporaryDirectory(prefix="homer-bench-serve-") as scratch:
        if config.policy is not None:
            if not Path(config.policy, "keypose").is_dir():
                print(f"homer bench serve: --policy {config.policy} has no keypose/ checkpoint folder", file=sys.stderr)
                return 2
            policy_dir, policy_label = str(config.policy), str(config.policy)
        else:
            from homer_policy.tiny import save_tiny_policies  # torch: the policy extra

            policy_dir = str(save_tiny_policies(Path(scratch) / "tiny", cameras=BENCH_CAMERAS))
            policy_label = "tiny random checkpoints (homer_policy.tiny, 3 cameras)"
        started = time.perf_counter()
        obs = _scene_observation(config.task, config.seed_start)
        out: dict[str, Any] = {
            "bench": "serve",
            "cpu_count": os.cpu_count(),
            "load_average_1m_start": round(os.getloadavg()[0], 2),
        }
        try:
            if not concurrent.clients_only:
                out |= _per_call_and_loop(policy_dir, policy_label, obs, config)
            if concurrent.clients:
                from homer.clients.bench.loadtest import measure_concurrent  # torch: the policy extra

                concurrent_dir = str(config.policy or DEFAULT_POLICY_DIR)
                out["concurrent_clients"] = {"policy": concurrent_dir} | measure_concurrent(
                    concurrent_dir,
                    obs,
                    concurrent.clients,
                    concurrent.client_requests,
                    config.warmup,
                    concurrent.max_batch,
                    concurrent.batch_wait_ms,
                    concurrent.server_threads,
                    concurrent.client_rounds,
                )
        except ServiceFailed as exc:
            print(f"homer bench serve: {exc}", file=sys.stderr)
            return 1
        out["load_average_1m_end"] = round(os.getloadavg()[0], 2)
        out["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(out, indent=2))
    return 0
