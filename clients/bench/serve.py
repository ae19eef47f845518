"""``homer bench serve``: what the gRPC services cost over loopback, per call and per control step.

Starts the three real servers (``homer.services.launcher.launch_services``: one subprocess each, on
free ports of 127.0.0.1) with the checkpoints of ``--policy DIR`` -- by default freshly made
tiny random ones (``homer_policy.tiny``, dense policy on the three cameras), whose inference
is cheap, so that the numbers are about the plumbing -- and prints one JSON object:

- ``reference``: the round trip of a ``grpc.health.v1`` check, the cheapest call a server
  answers, measured in the same run; every ``round_trip_ms`` p50 is also given as a ratio of it.
- ``rpc``: for ``Locate`` (color backend, 3 frames of 128x128 RGB-D), ``Act`` keypose (a
  1024 x 6 cloud, with a salient point), ``Act`` dense (one frame per camera of the dense policy)
  and ``Solve``, on observations of a real ``cube`` scene, ``--requests`` timed calls each:
  ``client_call_ms`` (the public client's call, what the control loop pays), ``encode_ms``
  (building the request message: image encoding, tensor packing), ``round_trip_ms`` (a prepared
  request through a plain stub: serialisation, loopback transport, the server's decoding and
  compute), ``compute_ms`` (what the server reports: ``solve_time_ms`` / ``inference_time_ms``,
  which include its request decoding), ``transport_ms`` = round trip - compute per call, and
  ``transport_share`` = transport p50 / round-trip p50; ``client_decode_ms_p50`` = client call
  - encode - round trip (p50s; reply to numpy, retry wrapper). These calls run back to back;
  ``Solve.paced`` is the same call paced like the control loop (``PACED_GAP_S`` of other work
  before each call, so the server's threads are idle when it arrives) next to the in-process
  controller paced the same way, and their difference ``added_ms``: on a busy machine, waking
  an idle server costs more than a back-to-back round trip suggests.
- ``image_formats``: the same for ``Act`` dense and ``Locate`` with frames as png, raw and jpeg
  (p50s and request sizes), to choose ``--image-format``.
- ``control_loop``: ``homer eval`` of the same episodes in-process and ``--remote``
  (``--episodes`` seeds of ``--task`` capped at ``--max-steps``, ``--rounds`` times; each
  episode runs in both modes back to back, the order flipping every round): ms per control step
  of each mode, ``added_ms_per_step`` = the median over these pairs of (remote - in-process) ms
  per step, against the goal of at most ``GOAL_ADDED_MS`` ms; the RPCs a step makes on average (Solve
  every step, Act per keypose decision or dense chunk, Locate per keypose decision of
  HoMeR-Cond), and where the remote step's call time goes, per step and method:
  ``client_side_ms_per_step`` (the clients' calls as the loop makes them: message building,
  the call, the reply to numpy), ``call_ms_per_step`` (the gRPC calls alone, from a
  ``homer_client.channel.CallStats`` interceptor), ``server_compute_ms_per_step`` (what the servers
  report -- work the in-process run does too, plus the servers' request decoding) and
  ``transport_and_handling_ms_per_step`` (call - compute). The remote run solves ahead as
  ``homer eval --remote`` does by default (``homer.clients.remote.RemoteController``: the next
  ``Solve`` is sent as soon as its target is known -- inside a dense chunk when the current solve
  answers, on a keypose's way when the physics has stepped -- and runs while the simulator
  steps and renders; ``--no-solve-ahead`` measures without it);
  ``solved_ahead_per_step`` is the share of steps whose solve was answered that way, and their
  client-side time is the wait for it. ``estimated_added_ms_per_step`` =
  client side - server compute, an estimate of the added time that does not depend on the
  noise of the simulator's own step time (it leaves out the servers' request decoding, so it
  errs low by that much), with ``goal_met_by_estimate``. ``same_results`` says whether both modes gave the same episodes
  (expected for the lossless png and raw formats).

``--image-format auto`` (default) measures what ``homer eval --remote`` sends by default:
``raw`` frames to servers on this machine (``homer.clients.remote.image_format_for``).

``--clients N`` adds ``concurrent_clients``: N robots (one channel and session each) calling
``Act`` back to back against a policy server run one request at a time (``--max-batch 1``) and
one that batches (``--max-batch``, ``--batch-wait-ms``), both with ``--server-threads``,
their series alternating over ``--client-rounds``, keypose and dense: Acts/s, p50/p95 latency,
the servers' batch sizes and the in-process forward time at batch 1 vs N
(:mod:`homer.clients.bench.loadtest`). It uses ``--policy`` if given, else the shipped policy
(``homer_policy.pretrained``): batching is about the cost of real models, not of tiny ones.
``--clients-only`` measures only that section.

The control-step times include rendering and physics, which dominate; on a busy machine the
difference of two such numbers is noisy (see ``added_ms_per_step_pairs``), which is why the
per-step decomposition is given as well. Both modes run torch with one thread (the policy server
with ``--threads 1``), so they compute the same floats and the comparison is like for like.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from homer.services.policy.batching import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH

GOAL_ADDED_MS = 3.0
PACED_GAP_S = 0.03  # about the rest of a simulated control step on a CPU (physics, rendering, cloud)
BENCH_CAMERAS: tuple[str, ...] = ("base1", "base2", "wrist")


def register_bench(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="gRPC services: per-call latency (transport vs compute) and remote vs in-process control loop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--requests", type=int, default=50, help="timed calls per RPC kind and format (default 50)")
    parser.add_argument("--warmup", type=int, default=5, help="untimed calls before each timed series (default 5)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes (seeds) of the control loop (default 2)")
    parser.add_argument(
        "--max-steps",
        type=int,
        default=60,
        help="control steps per episode at most (default 60: with the tiny checkpoints a keypose runs its 40-step "
        "budget, so a dense chunk and a second keypose decision come after step 40)",
    )
    parser.add_argument("--rounds", type=int, default=3, help="times each episode runs in each mode (default 3)")
    parser.add_argument("--task", default="cube", help="simulated task of the control loop (default cube)")
    parser.add_argument("--seed-start", type=int, default=100000, help="first episode seed (default 100000)")
    parser.add_argument(
        "--policy",
        default=None,
        metavar="DIR",
        help="run folder with keypose/ and dense/ checkpoints (default: tiny random ones in a temporary folder)",
    )
    parser.add_argument(
        "--image-format",
        choices=("auto", "png", "jpeg", "raw"),
        default="auto",
        help="how frames travel in the rpc section and the remote control loop; auto (default) = what "
        "homer eval --remote picks: raw on loopback",
    )
    parser.add_argument(
        "--solve-ahead",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the remote control loop sends each next Solve as soon as its target is known, as homer eval "
        "--remote does (default on; --no-solve-ahead measures one call per step on the critical path)",
    )
    parser.add_argument("--skip-loop", action="store_true", help="only the per-call measurements")
    concurrent = parser.add_argument_group("several robots against one policy server (concurrent_clients)")
    concurrent.add_argument("--clients", type=int, default=0, help="concurrent clients; 0 (default) skips the section")
    concurrent.add_argument("--clients-only", action="store_true", help="measure only the concurrent_clients section")
    concurrent.add_argument(
        "--client-requests", type=int, default=16, help="timed Act calls per client, kind and server (default 16)"
    )
    concurrent.add_argument(
        "--client-rounds", type=int, default=4, help="rounds the two servers' series alternate in (default 4)"
    )
    concurrent.add_argument(
        "--max-batch",
        type=int,
        default=DEFAULT_MAX_BATCH,
        help="the batching server's --max-batch (default %(default)d)",
    )
    concurrent.add_argument(
        "--batch-wait-ms",
        type=float,
        default=DEFAULT_BATCH_WAIT_MS,
        help="the batching server's --batch-wait-ms (default %(default)g)",
    )
    concurrent.add_argument(
        "--server-threads", type=int, default=1, help="torch threads of both policy servers (default 1)"
    )
    parser.set_defaults(func=run)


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
    """The measurements of one RPC kind (see the module docstring).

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
    from homer.clients.sim.env import EnvConfig, HomerEnv

    with HomerEnv(task, EnvConfig(image_size=(128, 128))) as env:
        obs = env.reset(seed)
        obs["prompt"] = env.task.prompt()
        obs["target_point_world"] = np.asarray(env.task.target_point_world(env.model, env.data), dtype=np.float64)
    return obs


def measure_rpcs(
    addresses: dict[str, str], obs: dict[str, Any], image_format: str, repeats: int, warmup: int
) -> dict[str, Any]:
    """The ``reference``, ``rpc`` and ``image_formats`` sections (see the module docstring)."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from homer_client import wire
    from homer_client.channel import open_channel
    from homer_client.keypoints import KeypointClient, build_request
    from homer_client.policy import PolicyClient, observation_message
    from homer_client.v1 import keypoint_pb2_grpc, policy_pb2, policy_pb2_grpc, wbc_pb2, wbc_pb2_grpc
    from homer_client.wbc import WbcClient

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
        ee = np.asarray(obs["ee_pose_world"], dtype=np.float64)
        position, quaternion = ee[:3] + np.array([0.05, 0.0, 0.0]), ee[3:]
        wbc_stub = wbc_pb2_grpc.WholeBodyControllerStub(channels["wbc"])

        def solve_request() -> wbc_pb2.SolveRequest:
            return wbc_pb2.SolveRequest(
                q=q.tolist(),
                target=wire.pose_to_proto(position, quaternion, "target", normalize=False),
                mode="whole_body",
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
                session_id=policies[image_format].session_id, observation=observation, mode="keypose"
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
                return policy_pb2.ActRequest(session_id=client.session_id, observation=observation, mode="dense")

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
    from homer.services.wbc.server import controller_factory

    from homer_wbc.robot_model import load_robot_model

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


def _eval_args(
    policy_dir: str, task: str, episodes: int, max_steps: int, seed_start: int, *extra: str
) -> argparse.Namespace:
    from homer.clients.evaluate import add_eval_arguments

    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    return parser.parse_args(
        [
            "--task",
            task,
            "--episodes",
            str(episodes),
            "--max-steps",
            str(max_steps),
            "--seed-start",
            str(seed_start),
            *(() if "--remote" in extra else ("--policy", policy_dir)),
            *extra,  # remote: the server's checkpoints
        ]
    )


def _episode_key(result: Any) -> tuple:
    return (result.seed, result.steps, result.success, result.decisions, tuple(np.round(result.final_ee_pose_world, 9)))


def measure_control_loop(addresses: dict[str, str], policy_dir: str, args: argparse.Namespace) -> dict[str, Any]:
    """The ``control_loop`` section (see the module docstring).

    Each episode runs in-process and remote back to back (the order flips every round), and the
    added time is the median over these pairs of (remote - in-process) ms per step: the two
    runs of a pair are the same episode (same seed, same decisions) at nearly the same moment,
    which cancels most of a busy machine's drift.
    """
    import torch
    from homer.clients.evaluate import evaluate
    from homer.clients.remote import RemoteStack, image_format_for
    from homer_client.channel import CallStats

    torch.set_num_threads(1)  # as the policy server runs (--threads 1): a like-for-like comparison
    stats = CallStats()
    client_s: dict[str, float] = {}
    controllers: list[Any] = []
    seeds = [args.seed_start + i for i in range(args.episodes)]
    per_step_ms: dict[str, list[float]] = {"in_process": [], "remote": []}
    totals = {"in_process": [0.0, 0], "remote": [0.0, 0]}  # wall s, steps
    pairs_ms: list[float] = []
    same_results = True

    def episode(mode: str, seed: int) -> Any:
        common = (policy_dir, args.task, 1, args.max_steps, seed)
        if mode == "in_process":
            return evaluate(_eval_args(*common))[0].results[0]
        remote_args = _eval_args(
            *common,
            "--remote",
            "--wbc",
            addresses["wbc"],
            "--policy-server",
            addresses["policy"],
            "--keypoints",
            addresses["keypoints"],
            "--keypoint-server-backend",
            "color",
            "--image-format",
            args.image_format,
            "--solve-ahead" if args.solve_ahead else "--no-solve-ahead",
        )
        stack = RemoteStack.connect(remote_args, interceptors=[stats])  # its GetInfo calls are not counted below
        _time_client_calls(stack, client_s, controllers)
        try:
            return evaluate(remote_args, remote=stack)[0].results[0]
        finally:
            stack.close()

    for round_index in range(args.rounds):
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
        "task": args.task,
        "seeds": seeds,
        "max_steps": args.max_steps,
        "rounds": args.rounds,
        "image_format": image_format_for(addresses["policy"], args.image_format),
        "solve_ahead": bool(args.solve_ahead),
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
    policy_dir: str, policy_label: str, obs: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    """The ``reference``, ``rpc``, ``image_formats`` and ``control_loop`` sections, on the three servers."""
    from homer.clients.remote import image_format_for
    from homer.services.launcher import launch_services

    with launch_services(
        ["--policy", policy_dir, "--threads", "1"], keypoint_arguments=("--backend", "color")
    ) as services:
        addresses = {name: services.address(name) for name in ("wbc", "keypoints", "policy")}
        image_format = image_format_for(addresses["policy"], args.image_format)
        out: dict[str, Any] = {
            "policy": policy_label,
            "requests": args.requests,
            "image_format": image_format + (" (auto)" if args.image_format == "auto" else ""),
        }
        out |= measure_rpcs(addresses, obs, image_format, args.requests, args.warmup)
        if not args.skip_loop:
            out["control_loop"] = measure_control_loop(addresses, policy_dir, args)
    return out


def run(args: argparse.Namespace) -> int:
    from homer.services.launcher import ServiceFailed

    for flag in (
        "requests",
        "episodes",
        "max_steps",
        "rounds",
        "client_requests",
        "client_rounds",
        "max_batch",
        "server_threads",
    ):
        if getattr(args, flag) < 1:
            print(f"homer bench serve: --{flag.replace('_', '-')} must be >= 1", file=sys.stderr)
            return 2
    if args.warmup < 0 or args.clients < 0 or not 0 <= args.batch_wait_ms <= 1000:
        print("homer bench serve: --warmup and --clients must be >= 0, --batch-wait-ms in [0, 1000]", file=sys.stderr)
        return 2
    if args.clients_only and args.clients < 1:
        print("homer bench serve: --clients-only needs --clients N (N >= 1)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="homer-bench-serve-") as scratch:
        if args.policy:
            if not Path(args.policy, "keypose").is_dir():
                print(f"homer bench serve: --policy {args.policy} has no keypose/ checkpoint folder", file=sys.stderr)
                return 2
            policy_dir, policy_label = args.policy, args.policy
        else:
            from homer_policy.tiny import save_tiny_policies

            policy_dir = str(save_tiny_policies(Path(scratch) / "tiny", cameras=BENCH_CAMERAS))
            policy_label = "tiny random checkpoints (homer_policy.tiny, 3 cameras)"
        started = time.perf_counter()
        obs = _scene_observation(args.task, args.seed_start)
        out: dict[str, Any] = {
            "bench": "serve",
            "cpu_count": os.cpu_count(),
            "load_average_1m_start": round(os.getloadavg()[0], 2),
        }
        try:
            if not args.clients_only:
                out |= _per_call_and_loop(policy_dir, policy_label, obs, args)
            if args.clients:
                from homer.clients.bench.loadtest import measure_concurrent

                from homer_policy.pretrained import DEFAULT_POLICY_DIR

                concurrent_dir = args.policy or str(DEFAULT_POLICY_DIR)
                out["concurrent_clients"] = {"policy": concurrent_dir} | measure_concurrent(
                    concurrent_dir,
                    obs,
                    args.clients,
                    args.client_requests,
                    args.warmup,
                    args.max_batch,
                    args.batch_wait_ms,
                    args.server_threads,
                    args.client_rounds,
                )
        except ServiceFailed as exc:
            print(f"homer bench serve: {exc}", file=sys.stderr)
            return 1
        out["load_average_1m_end"] = round(os.getloadavg()[0], 2)
        out["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(out, indent=2))
    return 0
