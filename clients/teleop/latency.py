"""The measurement behind ``homer bench teleop`` (see :mod:`homer.clients.teleop.bench`)."""

from __future__ import annotations

import math
import sys
import tempfile
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import socketio
from homer.clients.software import cpu_cores, cpu_model, software_versions
from homer.clients.teleop.app import TeleopApp
from homer.clients.teleop.bench import TeleopBenchConfig
from homer.clients.teleop.config import TeleopConfig

CIRCLE_RADIUS_M = 0.05
CIRCLE_PERIOD_S = 4.0
ECHO_WAIT_S = 1.0


def _percentiles_ms(samples_s: list[float]) -> dict[str, float | int | None]:
    if not samples_s:
        return {"p50_ms": None, "p95_ms": None, "samples": 0}
    values = 1000.0 * np.asarray(samples_s)
    return {
        "p50_ms": round(float(np.percentile(values, 50)), 2),
        "p95_ms": round(float(np.percentile(values, 95)), 2),
        "samples": len(samples_s),
    }


def measure_latency(config: TeleopBenchConfig) -> dict[str, Any]:
    """Serve, send ``seconds`` of arm-mode messages at ``rate_hz``, report (see the bench's docstring)."""
    sent_at: dict[float, float] = {}
    rtts_s: list[float] = []
    lock = threading.Lock()

    def on_echo(timestamp: float) -> None:
        arrived = time.perf_counter()
        with lock:
            start = sent_at.pop(timestamp, None)
        if start is not None:
            rtts_s.append(arrived - start)

    with tempfile.TemporaryDirectory(prefix="homer-bench-teleop-") as directory:
        teleop_config = TeleopConfig(
            task=config.task,
            out=Path(directory) / "dataset",
            port=0,
            image_size=config.image_size,
            num_points=config.num_points,
        )
        with TeleopApp(teleop_config) as app:
            client = socketio.Client()
            client.on("echo", on_echo)
            client.connect(app.urls()[0], transports=["websocket"])
            period_s = 1.0 / config.rate_hz
            start = time.perf_counter()
            steps_before, missed_before = app.session.counts.steps, app.session.counts.missed_periods
            k = 0
            while (now := time.perf_counter()) - start < config.seconds:
                angle = 2.0 * math.pi * (now - start) / CIRCLE_PERIOD_S
                timestamp = time.time() * 1000.0 + k * 1e-6  # unique keys for the echo table
                message = {
                    "timestamp": timestamp,
                    "device_id": "bench",
                    "teleop_mode": "arm",
                    "position": {
                        "x": CIRCLE_RADIUS_M * math.sin(angle),
                        "y": 0.0,
                        "z": -CIRCLE_RADIUS_M * (1 - math.cos(angle)),
                    },
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "gripper_delta": 0.0,
                }
                with lock:
                    sent_at[timestamp] = time.perf_counter()
                client.send(message)
                k += 1
                time.sleep(max(0.0, start + k * period_s - time.perf_counter()))
            elapsed_s = time.perf_counter() - start
            time.sleep(ECHO_WAIT_S)
            client.disconnect()
            counts = app.session.counts
            latencies_s = list(app.session.latencies_s)
            result: dict[str, Any] = {
                "bench": "teleop",
                "messages_sent": k,
                "seconds": round(elapsed_s, 2),
                "arrival_to_target": _percentiles_ms(latencies_s),
                "echo_rtt": _percentiles_ms(rtts_s),
                "control_period_ms": round(1000.0 * app.session.config.period_s, 1),
                "control_steps": counts.steps - steps_before,
                "missed_periods": counts.missed_periods - missed_before,
                "messages": {"accepted": counts.accepted, "stale": counts.stale, "malformed": counts.malformed},
            }
    result["provenance"] = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cpu_model": cpu_model(),
        "cpu_cores": cpu_cores(),
        "command": "homer " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("homer") else " ".join(sys.argv),
        "config": {k: str(v) for k, v in asdict(config).items()},
        **software_versions(),
    }
    return result
