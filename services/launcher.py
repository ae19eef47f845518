"""``homer up``: the three HoMeR services as local processes, for machines without Docker.

Each service is ``homer <part> serve`` in a subprocess of its own (``python -m homer.cli``),
bound to 127.0.0.1 unless ``--host`` says otherwise, on its fixed port (``--port 0`` picks a free
one; the bound port is read from the server's ``serving ... on HOST:PORT`` line). ``homer up``
waits until every server answers its ``grpc.health.v1`` check, prints the addresses, and then
waits: Ctrl-C (SIGINT) or SIGTERM stops the services (SIGTERM, then SIGKILL after a grace
period). If one service dies, the others are stopped and the exit code is non-zero.

The same :func:`launch_services` context manager backs ``homer demo``, ``homer bench serve``
and the end-to-end tests. A token is passed to the servers through ``HOMER_TOKEN`` in their
environment, never on the command line where ``ps`` would show it.
"""

from __future__ import annotations

import argparse
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from homer.services.healthcheck import check
from homer_client.channel import TOKEN_ENV, token_or_env

DEFAULT_PORTS = {"wbc": 50051, "keypoints": 50052, "policy": 50053}
START_TIMEOUT_S = 120.0
STOP_GRACE_S = 15.0


class ServiceFailed(RuntimeError):
    """A service did not start, died, or did not stop cleanly."""


@dataclass
class ServiceProcess:
    """One running ``homer <part> serve`` subprocess."""

    name: str
    process: subprocess.Popen
    address: str
    log: list[str] = field(default_factory=list)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, grace_s: float = STOP_GRACE_S) -> int:
        """SIGTERM, then SIGKILL after ``grace_s``; returns the exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return int(self.process.returncode)


def _reader(process: subprocess.Popen, lines: queue.Queue[str | None], log: list[str]) -> None:
    assert process.stdout is not None
    for line in process.stdout:
        line = line.rstrip("\n")
        log.append(line)
        lines.put(line)
    lines.put(None)


@contextmanager
def service_process(
    name: str,
    arguments: Sequence[str],
    token: str | None = None,
    host: str = "127.0.0.1",
    port: int = 0,
    start_timeout_s: float = START_TIMEOUT_S,
    quiet: bool = True,
) -> Iterator[ServiceProcess]:
    """Run ``homer <name> serve --host H --port P <arguments>``; yield it once healthy; stop it after.

    Raises :class:`ServiceFailed` when it exits during start-up, is not healthy within
    ``start_timeout_s``, or exits with a non-zero code when stopped.
    """
    command = [sys.executable, "-m", "homer.cli", name, "serve", "--host", host, "--port", str(port), *arguments]
    env = dict(os.environ)
    if token:
        env[TOKEN_ENV] = token
    else:
        env.pop(TOKEN_ENV, None)
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT if quiet else None, text=True, env=env
    )
    lines: queue.Queue[str | None] = queue.Queue()
    log: list[str] = []
    threading.Thread(target=_reader, args=(process, lines, log), daemon=True).start()
    service = ServiceProcess(name, process, address="", log=log)
    try:
        deadline = time.monotonic() + start_timeout_s
        while not service.address:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServiceFailed(f"{name}: no 'serving' line within {start_timeout_s:g} s; output: {log[-5:]}")
            try:
                line = lines.get(timeout=remaining)
            except queue.Empty:
                continue
            if line is None:
                raise ServiceFailed(f"{name}: exited during start-up with code {process.wait()}; output: {log[-10:]}")
            if line.startswith("serving ") and " on " in line:
                service.address = line.rsplit(" on ", 1)[1].split()[0]
        while not check(service.address, timeout_s=2.0):
            if time.monotonic() > deadline or not service.alive():
                raise ServiceFailed(f"{name}: not healthy at {service.address}; output: {log[-10:]}")
            time.sleep(0.1)
        yield service
    finally:
        code = service.stop()
    if code not in (0, -signal.SIGTERM):
        raise ServiceFailed(f"{name}: exited with code {code} when stopped; output: {log[-10:]}")


@dataclass
class Services:
    """The addresses of the running services (``None`` where one was not started)."""

    processes: dict[str, ServiceProcess]

    def address(self, name: str) -> str:
        return self.processes[name].address

    def dead(self) -> list[str]:
        return [name for name, p in self.processes.items() if not p.alive()]


@contextmanager
def launch_services(
    policy_arguments: Sequence[str] | None,
    keypoint_arguments: Sequence[str] = ("--backend", "color"),
    wbc_arguments: Sequence[str] = (),
    token: str | None = None,
    host: str = "127.0.0.1",
    ports: dict[str, int] | None = None,
) -> Iterator[Services]:
    """WBC, keypoint and (if ``policy_arguments`` is not None) policy servers, healthy, in parallel."""
    ports = {name: 0 for name in DEFAULT_PORTS} if ports is None else ports
    wanted = {"wbc": wbc_arguments, "keypoints": keypoint_arguments}
    if policy_arguments is not None:
        wanted["policy"] = policy_arguments
    with ExitStack() as stack:
        processes = {
            name: stack.enter_context(service_process(name, args, token=token, host=host, port=ports.get(name, 0)))
            for name, args in wanted.items()
        }
        yield Services(processes)


def policy_arguments_from(args: argparse.Namespace) -> list[str]:
    """``homer policy serve`` flags from ``--policy`` / ``--keypose`` / ``--dense`` (default: the shipped policy)."""
    from homer_policy.pretrained import DEFAULT_POLICY_DIR

    out: list[str] = []
    if args.policy:
        out += ["--policy", args.policy]
    if args.keypose:
        out += ["--keypose", args.keypose]
    if args.dense:
        out += ["--dense", args.dense]
    return out or ["--policy", str(DEFAULT_POLICY_DIR)]


def _run(args: argparse.Namespace) -> int:
    token = token_or_env(args.token)
    ports = {name: getattr(args, f"{name}_port") for name in DEFAULT_PORTS}
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with launch_services(
            policy_arguments_from(args),
            keypoint_arguments=["--backend", args.keypoint_backend]
            + (["--model", args.molmo_model] if args.molmo_model else []),
            token=token,
            host=args.host,
            ports=ports,
        ) as services:
            for name, process in services.processes.items():
                print(f"{name:<9} serving on {process.address} (pid {process.process.pid})", flush=True)
            print("all services healthy; Ctrl-C stops them", flush=True)
            while not stop.wait(0.5):
                dead = services.dead()
                if dead:
                    print(f"homer up: {', '.join(dead)} died; stopping the others", file=sys.stderr)
                    return 1
            print("stopping the services", flush=True)
    except ServiceFailed as exc:
        print(f"homer up: {exc}", file=sys.stderr)
        return 1
    print("stopped", flush=True)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "up",
        help="start the WBC, keypoint and policy services as local processes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--policy",
        default=None,
        help="run folder with keypose/ and dense/ checkpoints (default: the shipped cpu policy)",
    )
    parser.add_argument("--keypose", default=None, help="keypose checkpoint folder for the policy server")
    parser.add_argument("--dense", default=None, help="dense checkpoint folder for the policy server")
    parser.add_argument(
        "--keypoint-backend", default="color", help="keypoint server backend: color (default), molmo, oracle"
    )
    parser.add_argument(
        "--molmo-model", default=None, help="MolMo weights folder or hub id (with --keypoint-backend molmo)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="interface the servers bind (default 127.0.0.1)")
    for name, port in DEFAULT_PORTS.items():
        parser.add_argument(
            f"--{name}-port", type=int, default=port, help=f"{name} server port (default {port}; 0 = any free)"
        )
    parser.add_argument("--token", default=None, help="shared-secret token for all services (or HOMER_TOKEN)")
    parser.set_defaults(func=_run)
