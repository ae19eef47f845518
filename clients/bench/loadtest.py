"""Several robots against one policy server: ``Act`` throughput and latency with and without batching
(the ``concurrent_clients`` section of ``homer bench serve``; its fields: docs/benchmarks.md).

Two real ``homer policy serve`` subprocesses run at once, ``--max-batch 1`` and ``--max-batch N``;
per kind, ``clients`` threads with a channel and a session each (separate robots) send the same
prepared request of a real scene back to back, all starting together.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
import torch
from homer.services.launcher import ServiceProcess, service_process
from homer.services.policy.batching import ACTIVE_S
from homer.services.policy.cli import BATCH_SIZES_PREFIX
from homer_client.channel import open_channel
from homer_client.policy import observation_message
from homer_client.v1 import policy_pb2, policy_pb2_grpc

from homer_policy.agent import proprio_from_obs
from homer_policy.checkpoint import load_policy


def _stats_ms(values_ms: list[float]) -> dict[str, float]:
    ms = np.asarray(values_ms, dtype=np.float64)
    return {
        "p50": round(float(np.percentile(ms, 50)), 3),
        "p95": round(float(np.percentile(ms, 95)), 3),
        "n": int(ms.size),
    }


def _requests(obs: dict[str, Any], salient: Any, cameras: tuple[str, ...]) -> dict[str, Callable[[str], Any]]:
    """``{kind: session id -> ActRequest}`` of the observation, frames as raw RGB."""
    keypose = observation_message(obs, point_cloud=True, salient_point=salient)
    dense = observation_message(obs, cameras=cameras, image_format="raw")
    return {
        "keypose": lambda session: policy_pb2.ActRequest(
            session_id=session, observation=keypose, policy_mode=policy_pb2.MODE_KEYPOSE
        ),
        "dense": lambda session: policy_pb2.ActRequest(
            session_id=session, observation=dense, policy_mode=policy_pb2.MODE_DENSE
        ),
    }


def _concurrent_series(address: str, kind: str, obs: dict[str, Any], clients: int, requests: int) -> dict[str, Any]:
    """``clients`` robots calling ``Act`` of ``kind`` back to back, ``requests`` calls each, all
    starting together: ``{"latency_ms": [...], "compute_ms": [...], "wall_s": ...}``."""
    channels = [open_channel(address) for _ in range(clients)]
    stubs = [policy_pb2_grpc.PolicyServiceStub(channel) for channel in channels]
    info = stubs[0].GetInfo(policy_pb2.PolicyInfoRequest(), timeout=30)
    salient = obs["target_point_world"] if info.conditioned else None
    build = _requests(obs, salient, tuple(info.cameras))[kind]
    prepared = [
        build(stub.Reset(policy_pb2.ResetRequest(seed=i), timeout=30).session_id) for i, stub in enumerate(stubs)
    ]
    latencies: list[list[float]] = [[] for _ in range(clients)]
    computes: list[list[float]] = [[] for _ in range(clients)]
    errors: list[BaseException] = []
    start = threading.Barrier(clients + 1)

    def robot(index: int) -> None:
        try:
            start.wait(timeout=300)
            for _ in range(requests):
                began = time.perf_counter()
                reply = stubs[index].Act(prepared[index], timeout=120)
                latencies[index].append(1e3 * (time.perf_counter() - began))
                computes[index].append(reply.inference_time_ms)
        except BaseException as exc:  # reported below
            errors.append(exc)
            start.abort()

    threads = [threading.Thread(target=robot, args=(i,)) for i in range(clients)]
    for thread in threads:
        thread.start()
    try:
        start.wait(timeout=300)
    except threading.BrokenBarrierError:
        pass
    began = time.perf_counter()
    for thread in threads:
        thread.join()
    wall_s = time.perf_counter() - began
    for channel in channels:
        channel.close()
    if errors:
        raise RuntimeError(f"{kind} client failed: {errors[0]!r}")
    return {
        "latency_ms": [ms for series in latencies for ms in series],
        "compute_ms": [ms for series in computes for ms in series],
        "wall_s": wall_s,
    }


def _summary(series: list[dict[str, Any]]) -> dict[str, Any]:
    """Acts/s over all rounds (calls / wall time) and the pooled latency statistics."""
    latencies = [ms for one in series for ms in one["latency_ms"]]
    return {
        "acts_per_s": round(len(latencies) / sum(one["wall_s"] for one in series), 2),
        "acts_per_s_per_round": [round(len(one["latency_ms"]) / one["wall_s"], 2) for one in series],
        "latency_ms": _stats_ms(latencies),
        "server_compute_ms": _stats_ms([ms for one in series for ms in one["compute_ms"]]),
    }


def _server(
    policy_dir: str, threads: int, max_batch: int, wait_ms: float, workers: int
) -> AbstractContextManager[ServiceProcess]:
    return service_process(
        "policy",
        [
            "--policy",
            policy_dir,
            "--device",
            "cpu",
            "--threads",
            str(threads),
            "--max-workers",
            str(workers),
            "--max-batch",
            str(max_batch),
            "--batch-wait-ms",
            f"{wait_ms:g}",
        ],
    )


def _batch_sizes(log: list[str]) -> dict[str, Any] | None:
    for _ in range(50):  # the reader thread may still be catching up with the last lines
        for line in reversed(log):
            if line.startswith(BATCH_SIZES_PREFIX):
                return json.loads(line[len(BATCH_SIZES_PREFIX) :])
        time.sleep(0.1)
    return None


def model_forward_ms(
    policy_dir: str, obs: dict[str, Any], batch: int, threads: int, repeats: int = 5
) -> dict[str, Any]:
    """In-process ``predict_batch`` at batch 1 and ``batch`` (median of ``repeats``)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        keypose, dense = load_policy(f"{policy_dir}/keypose"), load_policy(f"{policy_dir}/dense")
        proprio = proprio_from_obs(obs)
        salient = obs["target_point_world"] if keypose.config.conditioned else None
        images = np.stack([obs["rgb"][cam] for cam in dense.config.cameras])
        runs = {
            "keypose": lambda b: keypose.predict_batch([obs["point_cloud"]] * b, [proprio] * b, [salient] * b),
            "dense": lambda b: dense.predict_batch(
                [images] * b, [proprio] * b, [dense.make_generator(i) for i in range(b)]
            ),
        }
        out: dict[str, Any] = {}
        for kind, run in runs.items():
            times = {}
            for size in (1, batch):
                run(size)  # warm-up
                samples = []
                for _ in range(repeats):
                    began = time.perf_counter()
                    run(size)
                    samples.append(1e3 * (time.perf_counter() - began))
                times[size] = float(np.median(samples))
            out[kind] = {
                "batch_1_ms": round(times[1], 2),
                f"batch_{batch}_ms": round(times[batch], 2),
                "per_item_speedup": round(batch * times[1] / times[batch], 3),
            }
        return out
    finally:
        torch.set_num_threads(previous)


def measure_concurrent(
    policy_dir: str,
    obs: dict[str, Any],
    clients: int,
    requests: int,
    warmup: int,
    max_batch: int,
    wait_ms: float,
    threads: int,
    rounds: int = 4,
) -> dict[str, Any]:
    """The ``concurrent_clients`` section. The two servers' series alternate, ``rounds`` times
    (``requests / rounds`` calls per client each, after ``warmup`` untimed ones), so that a machine
    whose load drifts weighs on both settings alike."""
    settings = {"one_at_a_time": 1, "batched": max_batch}
    kinds = ("keypose", "dense")
    per_round = max(1, requests // rounds)
    out: dict[str, Any] = {
        "clients": clients,
        "requests_per_client": per_round * rounds,
        "rounds": rounds,
        "server_threads": threads,
        "max_batch": max_batch,
        "batch_wait_ms": wait_ms,
    }
    workers = max(8, clients + 2)
    with (
        _server(policy_dir, threads, 1, wait_ms, workers) as one,
        _server(policy_dir, threads, max_batch, wait_ms, workers) as batched,
    ):
        servers = {"one_at_a_time": one, "batched": batched}
        for label, kind in ((label, kind) for label in settings for kind in kinds):
            if warmup:
                _concurrent_series(servers[label].address, kind, obs, clients, warmup)
        series: dict[tuple[str, str], list[dict[str, Any]]] = {
            (label, kind): [] for label in settings for kind in kinds
        }
        lone: dict[tuple[str, str], list[dict[str, Any]]] = {key: [] for key in series}
        for index in range(rounds):
            for kind in kinds:
                for label in settings if index % 2 == 0 else list(settings)[::-1]:
                    series[label, kind].append(
                        _concurrent_series(servers[label].address, kind, obs, clients, per_round)
                    )
        time.sleep(ACTIVE_S)  # the robots above no longer count as active: the lone one is alone
        for index in range(rounds):
            for kind in kinds:
                for label in settings if index % 2 == 0 else list(settings)[::-1]:
                    lone[label, kind].append(
                        _concurrent_series(servers[label].address, kind, obs, 1, max(2, per_round // 2))
                    )
    for label in settings:
        out[label] = {kind: _summary(series[label, kind]) for kind in kinds}
        for kind in kinds:
            out[label][kind]["one_client_latency_ms"] = _summary(lone[label, kind])["latency_ms"]
        out[label]["batch_sizes"] = _batch_sizes(servers[label].log)
    out["throughput_ratio"] = {
        kind: round(out["batched"][kind]["acts_per_s"] / out["one_at_a_time"][kind]["acts_per_s"], 3) for kind in kinds
    }
    out["model_forward_ms"] = model_forward_ms(policy_dir, obs, clients, threads)
    return out
