"""``homer eval --ray ADDRESS``: the episodes on a Ray cluster's actors equal a serial run at one torch
thread, and the checkpoints reach the actors by content, named by its SHA-256."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import hashlib
import shutil
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from homer.clients.evaluate import evaluate
from homer.clients.evaluation import on_ray as eval_ray
from homer.clients.evaluation.config import parse_config
from homer.clients.evaluation.on_ray import CACHE_FOLDER, CHECKPOINT_FILES, local_cluster, materialise_checkpoint

from homer.cli import main
from homer_policy.checkpoint import load_policy
from tests.test_eval_workers import EPISODE, episode_floats, episode_key
from tests.tiny_policies import save_tiny_policies


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_policies(tmp_path_factory.mktemp("tiny") / "run")


@pytest.fixture(scope="module")
def worker_tmp(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The actors' temporary folder (``TMPDIR``), where their checkpoint cache lives."""
    return tmp_path_factory.mktemp("worker-tmp")


@pytest.fixture(scope="module")
def cluster(worker_tmp: Path) -> Iterator[str]:
    """A two-CPU Ray head on loopback (``ray start`` of this venv), ended with the module."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install '.[ray]')")
    with local_cluster(2, env={"TMPDIR": str(worker_tmp)}) as address:
        yield address


def content_sha256(folder: Path) -> str:
    """The SHA-256 of a checkpoint's files, names and bytes in name order (as the driver ships them)."""
    digest = hashlib.sha256()
    for name in sorted(CHECKPOINT_FILES):
        digest.update(name.encode() + b"\0" + hashlib.sha256((folder / name).read_bytes()).digest())
    return digest.hexdigest()


@pytest.mark.slow
def test_ray_evaluation_equals_the_serial_run_even_when_the_checkpoints_path_is_gone(
    run: Path, cluster: str, worker_tmp: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The serial reference at the actors' one torch thread; on Ray, the run folder is moved away
    as soon as the driver has read it, so the actors can only load what they were shipped."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        serial = evaluate(parse_config([*EPISODE, "--policy", str(run), "--workers", "1"]))[0]
    finally:
        torch.set_num_threads(before)
    hashes = {content_sha256(run / part) for part in ("keypose", "dense")}
    moved = tmp_path / "moved"
    read_checkpoint = eval_ray.read_checkpoint

    def read_then_move(directory: str | Path) -> dict[str, bytes]:
        files = read_checkpoint(directory)
        if Path(directory).name == "dense":  # read second: both have been read now
            shutil.move(run, moved)
        return files

    monkeypatch.setattr(eval_ray, "read_checkpoint", read_then_move)
    try:
        on_ray = evaluate(parse_config([*EPISODE, "--policy", str(run), "--ray", cluster]))[0]
    finally:
        shutil.move(moved, run)
    assert [r.seed for r in on_ray.results] == [r.seed for r in serial.results] == list(range(100000, 100004))
    for alone, remote in zip(serial.results, on_ray.results):
        assert episode_key(remote) == episode_key(alone)
        assert episode_floats(remote) == pytest.approx(episode_floats(alone), abs=1e-9)
    assert (on_ray.label, on_ray.successes, on_ray.software["torch_threads"]) == (serial.label, serial.successes, 1)
    cache = worker_tmp / CACHE_FOLDER
    assert {p.name for p in cache.iterdir()} == hashes
    for part in ("keypose", "dense"):
        cached = cache / content_sha256(run / part)
        assert {p.name: p.read_bytes() for p in cached.iterdir()} == {
            name: (run / part / name).read_bytes() for name in CHECKPOINT_FILES
        }


def test_a_cached_checkpoint_loads_without_its_source_and_is_written_once(run: Path, tmp_path: Path) -> None:
    source = tmp_path / "keypose"
    shutil.copytree(run / "keypose", source)
    files = eval_ray.read_checkpoint(source)
    digest = eval_ray.checkpoint_digest(files)
    assert digest == content_sha256(source)
    shutil.rmtree(source)
    folder = materialise_checkpoint(digest, lambda: files, tmp_path / "cache")
    assert folder == tmp_path / "cache" / digest and sorted(p.name for p in (tmp_path / "cache").iterdir()) == [digest]
    assert load_policy(folder).config.conditioned == load_policy(run / "keypose").config.conditioned
    assert materialise_checkpoint(digest, lambda: pytest.fail("fetched again"), tmp_path / "cache") == folder


def test_an_unreachable_ray_address_exits_2_naming_it(run: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as sock:  # a port nobody listens on: bound, never listening
        sock.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{sock.getsockname()[1]}"
        assert main(["eval", "--task", "cube", "--episodes", "2", "--policy", str(run), "--ray", address]) == 2
    err = capsys.readouterr().err
    assert f"--ray {address}: no Ray cluster answers there" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("flags", "named"),
    [(["--remote"], "--ray: in-process only"), (["--video-dir", "out/videos"], "--video-dir: not with --ray")],
)
def test_ray_refuses_remote_and_videos(flags: list[str], named: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--task", "cube", "--ray", "127.0.0.1:6379", *flags]) == 2
    assert named in capsys.readouterr().err
