"""The assembled teleoperation stack: simulator sink, dataset writer, session loop and web server.

:class:`TeleopApp` builds them from a :class:`~homer.clients.teleop.config.TeleopConfig`;
:meth:`TeleopApp.start` binds the server and starts the 10 Hz loop in a thread; :meth:`TeleopApp.stop`
stops both and discards an unfinished episode. With ``https`` the certificate in ``tls_dir`` is
reused while it names every address served, and written afresh otherwise.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import socket
import ssl
import threading
from collections.abc import Mapping
from pathlib import Path

import mujoco
from cryptography import x509
from homer.clients.sim.env import EnvConfig, HomerEnv
from homer.clients.teleop.config import TeleopConfig
from homer.clients.teleop.robot_sink import RobotSink, robot_sink
from homer.clients.teleop.server import TeleopServer
from homer.clients.teleop.session import SessionConfig, TeleopSession
from homer.clients.teleop.sink import SimulatorSink

from homer.certificates import write_self_signed
from homer_policy.data.store import DatasetWriter
from homer_robot.cameras.base import Camera

LOG = logging.getLogger(__name__)
CERTIFICATE_NAME = "teleop"
ANY_ADDRESS = ("0.0.0.0", "::")


def lan_address() -> str | None:
    """This machine's address on its default route (no packet is sent), or None offline."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))  # TEST-NET-1: routing only
            return str(probe.getsockname()[0])
        except OSError:
            return None


def served_hosts(host: str) -> list[str]:
    """The addresses a browser may use to reach a server bound to ``host``."""
    hosts = ["localhost", "127.0.0.1"]
    lan = lan_address() if host in ANY_ADDRESS else None
    for extra in (lan, None if host in ANY_ADDRESS else host):
        if extra is not None and extra not in hosts:
            hosts.append(extra)
    return hosts


def _certificate_names(cert_path: Path) -> set[str]:
    certificate = x509.load_pem_x509_certificate(cert_path.read_bytes())
    names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {str(n) for n in names.get_values_for_type(x509.DNSName)} | {
        str(n) for n in names.get_values_for_type(x509.IPAddress)
    }


def tls_context(directory: Path, hosts: list[str]) -> ssl.SSLContext:
    """A server context with the self-signed certificate for ``hosts`` in ``directory``."""
    cert_path, key_path = directory / f"{CERTIFICATE_NAME}.crt", directory / f"{CERTIFICATE_NAME}.key"
    wanted = {str(ipaddress.ip_address(h)) if _is_ip(h) else h for h in hosts}
    if not (cert_path.exists() and key_path.exists() and wanted <= _certificate_names(cert_path)):
        write_self_signed(directory, hosts, name=CERTIFICATE_NAME)
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    context.load_cert_chain(cert_path, key_path)
    return context


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def simulator_sink(config: TeleopConfig) -> SimulatorSink:
    """The simulated task's scene, cameras and whole-body controller as ``config`` says."""
    env_defaults = EnvConfig()
    env = HomerEnv(
        config.task,
        EnvConfig(
            image_size=(config.image_size, config.image_size),
            num_points=config.num_points,
            fps_max_candidates=max(env_defaults.fps_max_candidates, config.num_points),
            wbc=dataclasses.replace(env_defaults.wbc, collision_avoidance=config.collision_avoidance),
        ),
    )
    return SimulatorSink(env, config.control)


def tidybot_sink(config: TeleopConfig, cameras: Mapping[str, Camera] | None) -> RobotSink:
    """The robot through its WBC service (collision avoidance is the WBC server's own setting)."""
    return robot_sink(config.tidybot, config.control, config.task, config.image_size, config.num_points, cameras)


class TeleopApp:
    """Simulator, dataset, session and server for one ``homer teleop``."""

    def __init__(self, config: TeleopConfig, cameras: Mapping[str, Camera] | None = None) -> None:
        """``cameras``: already open robot cameras instead of ``--cameras`` (with ``--robot tidybot``)."""
        self.config = config
        self.sink = simulator_sink(config) if config.robot == "sim" else tidybot_sink(config, cameras)
        self.writer = DatasetWriter(
            config.out,
            **self.sink.dataset_layout,
            metadata={"mujoco_version": mujoco.__version__, "robot": config.robot},
        )
        self.session = TeleopSession(self.sink, self.writer, SessionConfig(seed_start=config.seed_start))
        self.hosts = served_hosts(config.host)
        context = tls_context(config.tls_dir, self.hosts) if config.https else None
        self.server = TeleopServer(self.session.receive, self.session.status, config.host, config.port, context)
        self._stop = threading.Event()
        self._loop = threading.Thread(target=self._run_loop, name="homer-teleop-loop", daemon=True)
        self.failed = threading.Event()

    def _run_loop(self) -> None:
        """The session's loop, then its close, on one thread (the simulator's GL context is that thread's)."""
        try:
            self.session.run(self._stop)
        except Exception:
            LOG.exception("the teleop loop stopped; the robot holds")
            self.failed.set()
        finally:
            self.session.close()

    def urls(self) -> list[str]:
        """Where to open the page: the bound address, or every served one when bound to all."""
        hosts = self.hosts if self.config.host in ANY_ADDRESS else [self.config.host]
        return [f"{self.server.scheme}://{f'[{h}]' if ':' in h else h}:{self.server.port}/" for h in hosts]

    def start(self) -> None:
        try:
            self.server.start()
        except BaseException:
            self.session.close()
            raise
        self._loop.start()
        while not self.session.ready.wait(0.1):
            if self.failed.is_set() or not self._loop.is_alive():
                self.server.stop()
                raise RuntimeError("the simulator did not start; see the log")

    def stop(self) -> None:
        self._stop.set()
        if self._loop.is_alive():
            self._loop.join()
        self.server.stop()

    def __enter__(self) -> TeleopApp:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
