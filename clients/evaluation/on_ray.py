"""``homer eval --ray ADDRESS``: one evaluation's episodes on the actors of a Ray cluster.

The driver reads each checkpoint folder's files (``config.json``, ``model.safetensors``: raw bytes,
never a pickled model), puts them in the object store once and hands the actors a
:class:`ShippedCheckpoint` named by the SHA-256 of that content. An actor writes it into a cache
folder of that name on its machine if none is there, and loads from it, so no path of the driver's
is read on the cluster. Each actor prepares its environment and agent once, runs torch on one
thread (as ``--workers``), and takes the next episode when it finishes one; the results come back
in episode order.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from homer.clients.evaluation.workers import THREAD_VARIABLES, WORKER_TORCH_THREADS, limit_torch_threads

from homer_policy.checkpoint import CONFIG_FILE, MODEL_FILE, check_safetensors_file, read_config

S = TypeVar("S")
R = TypeVar("R")

CHECKPOINT_FILES = (CONFIG_FILE, MODEL_FILE)
"""What :func:`homer_policy.checkpoint.load_policy` reads of a checkpoint folder."""
CACHE_FOLDER = "homer-ray-checkpoints"
"""Under the worker machine's temporary folder: one folder per checkpoint, named by its SHA-256."""


class RayClusterError(ValueError):
    """A Ray cluster that cannot be reached or used (``homer eval`` exits 2 with its message)."""


def checkpoint_digest(files: dict[str, bytes]) -> str:
    """The SHA-256 of a checkpoint's content: each file's name and bytes, in name order."""
    digest = hashlib.sha256()
    for name in sorted(files):
        digest.update(name.encode() + b"\0" + hashlib.sha256(files[name]).digest())
    return digest.hexdigest()


def read_checkpoint(directory: str | Path) -> dict[str, bytes]:
    """The files of checkpoint ``directory`` that loading it reads, by name; a folder that is no
    checkpoint is refused here, as loading it would (:class:`CheckpointError`)."""
    read_config(directory)
    check_safetensors_file(Path(directory) / MODEL_FILE)
    return {name: (Path(directory) / name).read_bytes() for name in CHECKPOINT_FILES}


def materialise_checkpoint(digest: str, files: Callable[[], dict[str, bytes]], root: Path | None = None) -> Path:
    """The cache folder ``root/<digest>`` holding the checkpoint; written from ``files()`` if missing.

    Written into a temporary folder renamed into place, so a folder of that name is complete; an
    actor that loses the race to another on the same machine keeps the other's."""
    root = Path(tempfile.gettempdir()) / CACHE_FOLDER if root is None else root
    target = root / digest
    if target.is_dir():
        return target
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{digest}.{uuid.uuid4().hex}.tmp"
    tmp.mkdir()
    for name, content in files().items():
        (tmp / name).write_bytes(content)
    try:
        tmp.rename(target)
    except OSError:  # another actor renamed its copy first
        shutil.rmtree(tmp)
    return target


@dataclass(frozen=True)
class ShippedCheckpoint:
    """A checkpoint in the object store: its content's SHA-256 and the reference to its files."""

    sha256: str
    files: Any  # a ray.ObjectRef of dict[str, bytes]

    def local_path(self) -> str:
        """Where the checkpoint is on this machine (fetched from the object store if not cached)."""
        import ray

        return str(materialise_checkpoint(self.sha256, lambda: ray.get(self.files)))


def ship_checkpoint(directory: str | None) -> ShippedCheckpoint | None:
    """``directory``'s files put in the object store (``None`` stays ``None``)."""
    if directory is None:
        return None
    import ray

    files = read_checkpoint(directory)
    return ShippedCheckpoint(checkpoint_digest(files), ray.put(files))


class EpisodeActor:
    """A Ray actor: ``setup(*checkpoint folders, *setup_args)`` once, then ``task(state, i)`` per call."""

    def __init__(
        self, setup: Callable[..., Any], checkpoints: Sequence[ShippedCheckpoint | None], setup_args: Sequence[Any]
    ) -> None:
        limit_torch_threads()
        folders = [None if c is None else c.local_path() for c in checkpoints]
        self.state = setup(*folders, *setup_args)

    def run(self, task: Callable[[Any, int], R], index: int) -> R:
        return task(self.state, index)


def _probe(address: str) -> None:
    """Raise :class:`RayClusterError` naming ``address`` unless it is ``host:port`` and answers TCP
    (``auto``, the cluster ``ray start`` began on this machine, is left to Ray to find)."""
    if address == "auto":
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise RayClusterError(f"--ray {address}: expected HOST:PORT of a Ray head (e.g. 10.0.0.5:6379) or auto")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as exc:
        raise RayClusterError(
            f"--ray {address}: no Ray cluster answers there ({exc}); start one with `ray start --head`"
        ) from None


def _require_ray() -> None:
    if importlib.util.find_spec("ray") is None:
        raise RayClusterError("--ray needs the ray extra: pip install 'homer[ray]'")


@contextmanager
def connected(address: str) -> Iterator[Any]:
    """The ``ray`` module connected to the cluster at ``address`` as a driver, disconnected after."""
    _probe(address)
    _require_ray()
    import ray

    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # a version mismatch, a missing auth token, a port that is not Ray's
        raise RayClusterError(f"--ray {address}: {type(exc).__name__}: {exc}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def map_on_ray(
    address: str,
    setup: Callable[..., S],
    checkpoints: Sequence[str | None],
    setup_args: Sequence[Any],
    task: Callable[[S, int], R],
    count: int,
    workers: int,
    on_result: Callable[[R], None],
) -> list[R]:
    """``[task(state, i) for i in range(count)]`` on ``workers`` Ray actors (0: the cluster's CPUs;
    at most those and one per task), each with ``state = setup(*checkpoint folders, *setup_args)``
    where the folders are ``checkpoints`` shipped by content; ``on_result`` sees each result as it
    arrives. The first exception a task raises is raised here, after the actors are ended."""
    with connected(address) as ray:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        count_actors = max(1, min(workers or cpus, cpus, count))
        shipped = [ship_checkpoint(path) for path in checkpoints]
        env_vars = {name: str(WORKER_TORCH_THREADS) for name in THREAD_VARIABLES}
        env_vars["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "egl")
        actor_class = ray.remote(num_cpus=1, runtime_env={"env_vars": env_vars})(EpisodeActor)
        actors = [actor_class.remote(setup, shipped, tuple(setup_args)) for _ in range(count_actors)]
        results: dict[int, R] = {}
        running: dict[Any, tuple[Any, int]] = {}  # an episode's result reference -> (its actor, its index)
        pending = iter(range(count))
        try:
            for actor, index in zip(actors, pending):
                running[actor.run.remote(task, index)] = (actor, index)
            while running:
                (ref,), _ = ray.wait(list(running), num_returns=1)
                actor, index = running.pop(ref)
                results[index] = ray.get(ref)
                on_result(results[index])
                if (next_index := next(pending, None)) is not None:  # the actor that finished takes the next
                    running[actor.run.remote(task, next_index)] = (actor, next_index)
        finally:
            for actor in actors:
                ray.kill(actor)
    return [results[index] for index in range(count)]


# -- a cluster on this machine (the tests, ``homer bench evaluation``) ------------------------------
def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@contextmanager
def local_cluster(cpus: int, env: dict[str, str] | None = None) -> Iterator[str]:
    """A Ray head on loopback with ``cpus`` CPUs (``ray start`` of this Python), its address.

    Its processes start in a session of their own and end with it (SIGTERM, then SIGKILL), so no
    other Ray on this machine is touched. The cluster gets a fresh token (``RAY_AUTH_TOKEN``), set
    for this process too while it runs; ``env`` adds variables to the head's (and actors') environment."""
    _require_ray()
    port, token = _free_port(), secrets.token_hex(32)
    temp_dir = tempfile.mkdtemp(prefix="homer-ray-", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    command = [sys.executable, "-m", "ray.scripts.scripts", "start", "--head", "--node-ip-address", "127.0.0.1"]
    command += ["--port", str(port), "--num-cpus", str(cpus), "--include-dashboard=false"]
    command += ["--disable-usage-stats", "--temp-dir", temp_dir]
    head_env = {**os.environ, **(env or {}), "RAY_AUTH_TOKEN": token}
    head = subprocess.Popen(
        command, env=head_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    previous = os.environ.get("RAY_AUTH_TOKEN")
    try:
        output, _ = head.communicate(timeout=120)
        if head.returncode != 0:
            raise RayClusterError(f"ray start failed: {output.strip()[-2000:]}")
        os.environ["RAY_AUTH_TOKEN"] = token
        yield f"127.0.0.1:{port}"
    finally:
        if previous is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)
        else:
            os.environ["RAY_AUTH_TOKEN"] = previous
        _end_group(head.pid)  # the head's session: ray start and the daemons it left running
        shutil.rmtree(temp_dir, ignore_errors=True)


def _end_group(group: int, grace_s: float = 3.0) -> None:
    """SIGTERM the process group ``group``, SIGKILL what is left after ``grace_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(group, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + grace_s
        while time.monotonic() < deadline:
            try:
                os.killpg(group, 0)
            except ProcessLookupError:
                return
            time.sleep(0.1)
