"""``homer up``: the three HoMeR services as local processes, for machines without Docker.

Each service is ``homer <part> serve`` in a subprocess, on its port or a free one (``--port 0``,
read from its ``serving ... on HOST:PORT`` line). ``homer up`` waits for every health check, then
for Ctrl-C or SIGTERM, and stops all if one dies (exit 1). A token travels in ``HOMER_TOKEN``,
never on a command line (``ps``).
"""

from __future__ import annotations

import argparse
import logging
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
from homer.services.server import LogLevel, configure_logging
from homer_client.channel import TOKEN_ENV, token_or_env

from homer.config_cli import HelpFormatter, add_config_arguments, config_from_args, option
from homer_policy.pretrained import DEFAULT_POLICY_DIR

_LOGGER = logging.getLogger(__name__)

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
    tls_ca_path: str | os.PathLike[str] | None = None,
) -> Iterator[ServiceProcess]:
    """Run ``homer <name> serve --host H --port P <arguments>``; yield it once healthy (checked over TLS
    against ``tls_ca_path`` when the arguments turn TLS on); stop it after.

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
        while not check(service.address, timeout_s=2.0, tls_ca_path=None if tls_ca_path is None else str(tls_ca_path)):
            if time.monotonic() > deadline or not service.alive():
                raise ServiceFailed(f"{name}: not healthy at {service.address}; output: {log[-10:]}")
            time.sleep(0.1)
        yield service
    finally:
        code = service.stop()
    if code not in (0, -signal.SIGTERM):
        raise ServiceFailed(f"{name}: exited with code {code} when stopped; output: {log[-10:]}")


@dataclass
class RunningServices:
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
    tls: tuple[str | os.PathLike[str], str | os.PathLike[str]] | None = None,
) -> Iterator[RunningServices]:
    """WBC, keypoint and (if ``policy_arguments`` is not None) policy servers, healthy, in parallel;
    ``tls``: ``(certificate, key)`` PEM files every server serves TLS with."""
    ports = {name: 0 for name in DEFAULT_PORTS} if ports is None else ports
    wanted = {"wbc": list(wbc_arguments), "keypoints": list(keypoint_arguments)}
    if policy_arguments is not None:
        wanted["policy"] = list(policy_arguments)
    tls_arguments = [] if tls is None else ["--tls-cert", str(tls[0]), "--tls-key", str(tls[1])]
    with ExitStack() as stack:
        processes = {
            name: stack.enter_context(
                service_process(
                    name,
                    [*args, *tls_arguments],
                    token=token,
                    host=host,
                    port=ports.get(name, 0),
                    tls_ca_path=None if tls is None else tls[0],
                )
            )
            for name, args in wanted.items()
        }
        yield RunningServices(processes)


@dataclass(frozen=True)
class UpConfig:
    """``homer up``: the policy checkpoints, the keypoint backend, ports, token and logs."""

    policy: str | None = field(default=None, metadata=option(metavar="DIR"))
    """run folder with keypose/ and dense/ (default: the shipped cpu policy)"""
    keypose: str | None = field(default=None, metadata=option(metavar="CKPT_DIR"))
    """keypose checkpoint folder for the policy server"""
    dense: str | None = field(default=None, metadata=option(metavar="CKPT_DIR"))
    """dense checkpoint folder for the policy server"""
    keypoint_backend: str = field(default="color", metadata=option(metavar="NAME"))
    """keypoint server backend: color, molmo or oracle"""
    molmo_model: str | None = field(default=None, metadata=option(metavar="PATH_OR_ID"))
    """MolMo weights (with --keypoint-backend molmo)"""
    host: str = "127.0.0.1"
    """interface the servers bind"""
    wbc_port: int = field(default=DEFAULT_PORTS["wbc"], metadata=option(metavar="PORT"))
    """WBC server port, 0 = any free one"""
    keypoints_port: int = field(default=DEFAULT_PORTS["keypoints"], metadata=option(metavar="PORT"))
    """keypoint server port, 0 = any free one"""
    policy_port: int = field(default=DEFAULT_PORTS["policy"], metadata=option(metavar="PORT"))
    """policy server port, 0 = any free one"""
    token: str | None = None
    """token of all services (default: $HOMER_TOKEN if set)"""
    log_level: LogLevel = field(default="INFO", metadata=option(metavar="LEVEL"))
    """least severe records logged, here and by the servers"""


def policy_arguments(config: UpConfig) -> list[str]:
    """``homer policy serve`` flags from ``--policy`` / ``--keypose`` / ``--dense`` (default: the shipped policy)."""
    out: list[str] = []
    if config.policy:
        out += ["--policy", config.policy]
    if config.keypose:
        out += ["--keypose", config.keypose]
    if config.dense:
        out += ["--dense", config.dense]
    return out or ["--policy", str(DEFAULT_POLICY_DIR)]


def run_up(config: UpConfig) -> int:
    """Start the services, report their addresses, wait for a signal or a death; 0 after a clean stop."""
    configure_logging(config.log_level)
    logs = ["--log-level", config.log_level]
    keypoint_arguments = ["--backend", config.keypoint_backend]
    if config.molmo_model:
        keypoint_arguments += ["--model", config.molmo_model]
    ports = {name: getattr(config, f"{name}_port") for name in DEFAULT_PORTS}
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        with launch_services(
            policy_arguments(config) + logs,
            keypoint_arguments=keypoint_arguments + logs,
            wbc_arguments=logs,
            token=token_or_env(config.token),
            host=config.host,
            ports=ports,
        ) as services:
            for name, process in services.processes.items():
                _LOGGER.info("%-9s serving on %s (pid %d)", name, process.address, process.process.pid)
            _LOGGER.info("all services healthy; Ctrl-C stops them")
            while not stop.wait(0.5):
                dead = services.dead()
                if dead:
                    _LOGGER.error("%s died; stopping the others", ", ".join(dead))
                    return 1
            _LOGGER.info("stopping the services")
    except ServiceFailed as exc:
        _LOGGER.error("%s", exc)
        return 1
    _LOGGER.info("stopped")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "up",
        help="start the WBC, keypoint and policy services as local processes",
        description="Start the WBC, keypoint and policy servers as local processes; Ctrl-C stops them.",
        usage="%(prog)s [options]",
        formatter_class=HelpFormatter,
    )
    add_config_arguments(parser, UpConfig)
    parser.set_defaults(func=lambda args: run_up(config_from_args(UpConfig, args)))
