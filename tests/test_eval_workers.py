"""``homer eval --workers N``: the episodes on worker processes equal a serial run at one torch thread."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from homer.clients.benchmark import generalization as gen
from homer.clients.benchmark import settings
from homer.clients.benchmark.demos import DataInfo
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import parse_config, resolve_workers
from homer.clients.evaluation.results import EpisodeResult
from homer.clients.evaluation.workers import WORKER_TORCH_THREADS

from homer.cli import build_parser, main
from tests.tiny_policies import save_tiny_policies

EPISODE = ["--task", "cube_distractor", "--episodes", "4", "--max-steps", "25", "--regrasps", "1"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny_policies(tmp_path_factory.mktemp("tiny") / "run")


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """The serial reference runs at the workers' one torch thread (float reductions depend on it)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def episode_key(result: EpisodeResult) -> tuple:
    """What an episode did, but its floats."""
    return (
        result.seed,
        result.success,
        result.steps,
        result.terminated_by_policy,
        result.decisions,
        result.regrasps,
        result.error,
        result.scene,
        len(result.salient_points),
    )


def episode_floats(result: EpisodeResult) -> list[float]:
    """Its salient points, final end-effector pose and target point, flat."""
    return [x for point in result.salient_points for x in point] + [
        *result.final_ee_pose_world,
        *result.target_point_world,
    ]


@pytest.mark.slow
def test_workers_give_the_serial_episodes_in_seed_order(run: Path, one_torch_thread: None, tmp_path: Path) -> None:
    serial = evaluate(parse_config([*EPISODE, "--policy", str(run), "--workers", "1"]))[0]
    out, videos = tmp_path / "out", tmp_path / "videos"
    pooled_flags = ["--workers", "2", "--out", str(out), "--video-dir", str(videos), "--video-episodes", "2"]
    assert main(["eval", *EPISODE, "--policy", str(run), *pooled_flags]) == 0
    (written,) = json.loads((out / "results.json").read_text())
    parallel = [EpisodeResult(**result) for result in written["results"]]
    assert [r.seed for r in parallel] == [r.seed for r in serial.results] == list(range(100000, 100004))
    for alone, pooled in zip(serial.results, parallel):
        assert episode_key(pooled) == episode_key(alone)
        assert episode_floats(pooled) == pytest.approx(episode_floats(alone), abs=1e-9)
    assert sorted(p.name for p in videos.iterdir()) == [
        "cube_distractor_seed100000.mp4",
        "cube_distractor_seed100001.mp4",
    ]
    assert written["software"]["torch_threads"] == serial.software["torch_threads"] == 1
    assert (written["label"], written["successes"], written["episodes"]) == (serial.label, serial.successes, 4)


@pytest.mark.slow
def test_workers_keep_going_and_raise_as_a_serial_run(run: Path, tmp_path: Path) -> None:
    """An episode that crashes (its video cannot be opened: --video-dir is a file) is a failure
    with its error under --keep-going, and otherwise the error is raised, from workers as serially."""
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    crashing = ["--task", "cube", "--episodes", "3", "--max-steps", "2", "--policy", str(run)]
    crashing += ["--video-dir", str(not_a_folder), "--video-episodes", "2"]
    serial = evaluate(parse_config([*crashing, "--keep-going", "--workers", "1"]))[0].results
    pooled = evaluate(parse_config([*crashing, "--keep-going", "--workers", "2"]))[0].results
    assert [(r.seed, r.error) for r in pooled] == [(r.seed, r.error) for r in serial]
    assert [bool(r.error) for r in pooled] == [True, True, False]
    with pytest.raises(FileExistsError):
        evaluate(parse_config([*crashing, "--workers", "2"]))


@pytest.mark.parametrize("flags", [["--workers", "-1"], ["--workers", "2", "--remote"]])
def test_bad_workers_exit_2_naming_the_flag(flags: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--task", "cube", *flags]) == 2
    assert "--workers" in capsys.readouterr().err


def test_workers_default_to_the_cores_available_and_to_one_with_remote() -> None:
    many = ["--task", "cube", "--episodes", "1000"]
    assert resolve_workers(parse_config(many)) == len(os.sched_getaffinity(0))
    assert resolve_workers(parse_config([*many[:3], "3"])) == min(3, len(os.sched_getaffinity(0)))
    assert resolve_workers(parse_config([*many, "--remote"])) == 1
    assert resolve_workers(parse_config([*many, "--workers", "1"])) == 1


def test_a_benchmark_cells_key_ignores_where_it_runs_but_counts_the_workers_one_thread(tmp_path: Path) -> None:
    """``--workers`` and ``--ray`` do not change a generalization cell's episodes, but the torch
    thread count they run at does: one on workers or Ray, torch's own serially."""
    data = DataInfo(tmp_path / "data", 2, 64, [0, 1])
    runs = {run: {"path": str(tmp_path / run), "sha256": f"sha-{run}", "step": 2} for run in settings.RUNS}
    method, variant = settings.METHODS["homer_cond"], settings.VARIANTS["cube"]

    def key(*argv: str) -> dict:
        config = settings.config_from_namespace(build_parser().parse_args(["benchmark", "generalization", *argv]))
        cell = gen.cell_config(method, variant, config, data, runs, None)
        assert (cell.workers, cell.ray) == (config.workers, config.ray)
        return gen.cell_key(method.name, variant.name, cell, runs)

    pooled = key("--workers", "2", "--episodes", "4")
    assert pooled == key("--ray", "10.0.0.5:6379", "--episodes", "4") == key("--workers", "3", "--episodes", "4")
    assert pooled["inference_threads"] == WORKER_TORCH_THREADS
    serial = key("--workers", "1", "--episodes", "4")
    assert serial == {**pooled, "inference_threads": torch.get_num_threads()}
