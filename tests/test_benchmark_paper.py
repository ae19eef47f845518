"""``homer benchmark paper`` at tiny scale: real collection, real training steps, real episodes."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from homer.clients.benchmark import demos, paper, paper_settings, stages, training
from homer.clients.benchmark.report import Table, markdown
from homer.clients.benchmark.settings import GeneralizationConfig
from homer.clients.sim.collect import CollectConfig, collect

from homer.cli import build_parser, main
from homer_policy.train.cli import DenseTrainConfig, KeyposeTrainConfig, TrainRunConfig

TINY = [
    "--demos",
    "2",
    "--episodes",
    "1",
    "--max-steps",
    "10",
    "--steps",
    "2",
    "--train-batch-size",
    "2",
    "--train-workers",
    "0",
    "--image-size",
    "64",
    "--workers",
    "1",
]
HAS_BASE_ARM = "control" in {f.name for f in dataclasses.fields(CollectConfig)}


def exit_code(argv: list[str]) -> int:
    """``homer`` exit code, whether argparse exits or the command returns."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def folders(tmp_path: Path) -> list[str]:
    return ["--data", str(tmp_path / "data"), "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]


def parse(argv: list[str]) -> paper_settings.PaperConfig:
    return paper_settings.config_from_namespace(build_parser().parse_args(["benchmark", "paper", *argv]))


def info(path: Path) -> demos.DataInfo:
    return demos.DataInfo(path=path, episodes=20, image_size=64, seeds=list(range(20)))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--tasks", "cube,kitchen"], "unknown task 'kitchen'"),
        (["--methods", "homer,dp"], "unknown method 'dp'"),
        (["--train-seeds", "0,x"], "expected seeds like 0,1,2"),
        (["--train-seeds", "-1"], "expected seeds >= 0"),
        (["--seed-start", "10"], "below the held-out evaluation seeds"),
        (["--no-collect"], "--no-collect forbids collecting"),
        (["--train-workers", "-1"], "--train-workers must be >= 0"),
        (["--cells-from", "nowhere"], "--cells-from nowhere: there is no paper.json in it"),
        (["--cells-from", ","], "expected folders like out/a,out/b"),
    ],
)
def test_bad_input_exits_2_with_a_message_that_names_it(tmp_path, capsys, extra, message) -> None:
    assert exit_code(["benchmark", "paper", *folders(tmp_path), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "runs").exists()


def test_a_data_folder_holding_another_tasks_or_another_controls_episodes_exits_2(tmp_path, capsys) -> None:
    assert collect(CollectConfig(task="cube", out=tmp_path / "data" / "cabinet", episodes=1, image_size=32)) == 0
    argv = ["benchmark", "paper", *folders(tmp_path), "--tasks", "cabinet", "--methods", "homer", "--demos", "1"]
    assert exit_code(argv) == 2
    assert "is a 'cube' demonstration; this folder is for 'cabinet' demonstrations" in capsys.readouterr().err
    shutil.copytree(tmp_path / "data" / "cabinet", tmp_path / "data" / "cube_base_arm")
    argv = ["benchmark", "paper", *folders(tmp_path), "--tasks", "cube", "--methods", "homer_ba", "--demos", "1"]
    assert exit_code(argv) == 2
    assert "is a whole_body demonstration; this folder is for base_arm demonstrations" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_the_runs_are_laid_out_per_task_and_seed_on_the_data_of_their_control(tmp_path) -> None:
    config = parse(["--runs", "runs/paper", "--steps", "7"])
    assert paper_settings.data_path(config, "cube", "whole_body") == GeneralizationConfig().data == Path("data/cube")
    assert paper_settings.data_path(config, "cabinet", "base_arm") == Path("data/cabinet_base_arm")
    data = info(Path("data/cabinet_base_arm"))
    trains = paper_settings.method_trains(paper_settings.METHODS["homer_ba"], config, "cabinet", data, seed=1)
    assert list(trains) == ["keypose_base_arm_seed1", "dense_base_arm_seed1"]
    keypose, dense = trains.values()
    assert isinstance(keypose, KeyposeTrainConfig) and not keypose.cond
    assert isinstance(dense, DenseTrainConfig) and not dense.all_steps
    assert keypose.run == TrainRunConfig(
        data=Path("data/cabinet_base_arm"),
        out=Path("runs/paper/cabinet/keypose_base_arm_seed1"),
        preset="cpu",
        episodes=tuple(range(20)),
        steps=7,
        seed=1,
    )
    dp = paper_settings.method_trains(paper_settings.METHODS["dp_wbc"], config, "cube", info(Path("data/cube")), 0)
    assert list(dp) == ["dense_all_steps"] and dp["dense_all_steps"].all_steps
    assert dp["dense_all_steps"].run.out == Path("runs/paper/cube/dense_all_steps")
    homer = paper_settings.method_trains(paper_settings.METHODS["homer"], config, "cube", info(Path("data/cube")), 0)
    assert homer["keypose"].run.steps == 7  # --steps; unset, the preset's
    assert parse([]).train_seeds == (0,) and parse(["--train-seeds", "0,1,2"]).train_seeds == (0, 1, 2)


@pytest.mark.parametrize(
    ("argv", "keypose", "dense", "batch", "dp_steps"),
    [
        ([], (700, 16), (6000, 32), 32, 6350),  # the cpu preset: 11,200 + 192,000 samples
        (["--steps", "5", "--train-batch-size", "3"], (5, 3), (5, 3), 3, 10),
        (["--steps", "3", "--train-batch-size", "4"], (3, 4), (3, 4), 4, 6),
    ],
)
def test_a_dp_baseline_sees_as_many_samples_as_its_homer(argv, keypose, dense, batch, dp_steps) -> None:
    config = parse(argv)
    for dp, homer in (("dp_wbc", "homer"), ("dp_ba", "homer_ba")):
        data = info(Path("d"))
        reference = list(paper_settings.method_trains(paper_settings.METHODS[homer], config, "cube", data, 0).values())
        assert [training.samples_seen(t) for t in reference] == [keypose[0] * keypose[1], dense[0] * dense[1]]
        (baseline,) = paper_settings.method_trains(paper_settings.METHODS[dp], config, "cube", data, 0).values()
        assert baseline.run.steps == dp_steps
        samples = keypose[0] * keypose[1] + dense[0] * dense[1]
        assert dp_steps == -(-samples // batch) and training.samples_seen(baseline) >= samples
    assert paper_settings.fair_steps(reference, baseline) == dp_steps


def test_the_table_shows_the_papers_figures_beside_ours_with_each_seeds_figure() -> None:
    methods = [("dp_wbc", "DP (WBC)"), ("homer", "HoMeR"), ("homer_no_retries", "HoMeR (no retries)")]
    tasks = [(t, label) for t, label in paper_settings.TASKS.items()]
    per_seed = {"homer": {"cube": [18, 20, 19], "dishwasher": [15, 15, 15], "cabinet": [20, 19, 17]}}
    successes = {m: {t: sum(ks) / len(ks) for t, ks in row.items()} for m, row in per_seed.items()}
    paper_figures = {
        m: dict(zip(paper_settings.TASKS, paper_settings.METHODS[m.split("_no")[0]].paper)) for m, _ in methods
    }
    table = Table(methods, tasks, 20, successes, paper_figures, 20, "homer", paper_settings.GOAL, per_seed=per_seed)
    text = markdown(table, "t", "d", goal_title="HoMeR at least 19, 15, 19", paper_beside=True)
    assert "| method | Cube | Cube (paper) | Dishwasher | Dishwasher (paper) | Cabinet | Cabinet (paper) |" in text
    assert "| HoMeR | 19/20 (18, 20, 19) | 18/20 | 15/20 (15, 15, 15) | 13/20 | 18.7/20 (20, 19, 17) | 17/20 |" in text
    assert "| DP (WBC) | — | 9/20 | — | 9/20 | — | 11/20 |" in text
    assert "| HoMeR (no retries) | — | 18/20 | — | 13/20 | — | 17/20 |" in text
    assert "## Goal: HoMeR at least 19, 15, 19" in text
    assert "| met? | **met** | **met** | not met |" in text
    assert "## Paper" not in text  # beside ours, not a table of its own


def test_a_cell_is_taken_from_another_folder_only_where_its_key_is_equal() -> None:
    key = {"row": "homer", "task": "cube", "seed": 0, "checkpoints": {"cube/dense": "ab12"}}
    mine = {"homer/cube/seed0": {"key": {**key, "checkpoints": {"cube/dense": "old"}}, "successes": 3}}
    theirs = {"homer/cube/seed0": {"key": key, "successes": 5}, "dp_wbc/cube/seed0": {"key": key, "successes": 1}}
    cache = stages.CellCache(mine, [(Path("out/a"), {}), (Path("out/b"), theirs)])
    assert cache.find("homer/cube/seed0", key) == (theirs["homer/cube/seed0"], Path("out/b"))
    assert cache.find("homer/cube/seed0", mine["homer/cube/seed0"]["key"]) == (mine["homer/cube/seed0"], None)
    assert cache.find("dp_wbc/cube/seed0", {**key, "seed": 1}) is None
    assert cache.find("homer/cube/seed1", key) is None


def _calls(monkeypatch) -> tuple[list[str], list[tuple[str, str, int]]]:
    """Count the training runs and evaluation cells the benchmark starts."""
    trained: list[str] = []
    evaluated: list[tuple[str, str, int]] = []
    real_train, real_evaluate = training.train_policy, paper.evaluate

    def counting_train(config):
        trained.append(Path(config.run.out).name)
        return real_train(config)

    def counting_evaluate(config):
        evaluated.append((config.label, config.task, config.agent.regrasps))
        return real_evaluate(config)

    monkeypatch.setattr(training, "train_policy", counting_train)
    monkeypatch.setattr(paper, "evaluate", counting_evaluate)
    return trained, evaluated


@pytest.mark.slow
def test_the_whole_body_methods_train_evaluate_and_resume_only_what_is_missing(tmp_path, monkeypatch, capsys) -> None:
    from PIL import Image

    trained, evaluated = _calls(monkeypatch)
    argv = ["benchmark", "paper", *folders(tmp_path), *TINY, "--tasks", "cube", "--methods", "dp_wbc,homer"]
    assert main([*argv, "--train-seeds", "0,1"]) == 0
    printed = capsys.readouterr()
    assert sorted(trained) == sorted(
        ["dense_all_steps", "keypose", "dense", "dense_all_steps_seed1", "keypose_seed1", "dense_seed1"]
    )
    assert sorted(evaluated) == sorted(
        [("DP (WBC)", "cube", 4), ("HoMeR", "cube", 4), ("HoMeR (no retries)", "cube", 0)] * 2
    )
    for stage in ("data", "train cube/keypose_seed1", "evaluate homer_no_retries/cube/seed1"):
        assert re.search(rf"  {stage}.*: .*, \d+\.\d s", printed.err), stage

    out = tmp_path / "out"
    document = json.loads((out / "paper.json").read_text())
    assert set(document["cells"]) == {
        f"{r}/cube/seed{s}" for r in ("dp_wbc", "homer", "homer_no_retries") for s in (0, 1)
    }
    for cell in document["cells"].values():
        assert cell["episodes"] == 1 and cell["errors"] == 0 and cell["results"][0]["seed"] == 100_000
    runs = document["runs"]
    assert runs["cube/keypose"]["samples_seen"] == 4 and runs["cube/dense"]["samples_seen"] == 4
    assert runs["cube/dense_all_steps"]["step"] == 4 and runs["cube/dense_all_steps"]["samples_seen"] == 8
    assert document["settings"]["train_seeds"] == [0, 1]
    # each run folder's stamp: its train config, the data, the demonstrations' seeds and fingerprint
    config = parse([*argv[2:], "--train-seeds", "0,1"])
    data = demos.ensure_data(tmp_path / "data" / "cube", "cube", 2, image_size=64, no_collect=True)
    for name, train in paper_settings.method_trains(paper_settings.METHODS["homer"], config, "cube", data, 1).items():
        stamp = json.loads((tmp_path / "runs" / "cube" / name / training.STAMP_FILE).read_text())
        assert stamp == {
            "train": training.train_identity(train),
            "data": str(data.path.resolve()),
            "seeds": [0, 1],
            "data_sha256": data.fingerprint,
        }

    text = (out / "paper.md").read_text()
    assert text.strip() in printed.out
    assert re.search(r"\| HoMeR \| [0-9.]+/1 \([01], [01]\) \| 18/20 \|", text)
    assert "samples seen on Cube, seed 0: DP (WBC) 8 (4 steps × 2); HoMeR 8 (2 steps × 2 + 2 steps × 2)" in text
    with Image.open(out / "paper.png") as image:
        assert image.format == "PNG" and image.size[0] >= 800

    # rerun: every run and every cell reused
    trained.clear()
    evaluated.clear()
    assert main([*argv, "--train-seeds", "0,1"]) == 0
    assert trained == [] and evaluated == []

    # cells evaluated under another --out (a run beside this one): taken into a new folder's table
    merged = tmp_path / "merged"
    capsys.readouterr()
    assert main([*argv, "--train-seeds", "0,1", "--out", str(merged), "--cells-from", str(out)]) == 0
    assert trained == [] and evaluated == []
    assert f"evaluate homer/cube/seed1: {document['cells']['homer/cube/seed1']['successes']}/1, taken from {out}" in (
        capsys.readouterr().err
    )
    assert json.loads((merged / "paper.json").read_text())["cells"] == document["cells"]

    # an interrupted benchmark: the results JSON lacks a cell and a run folder is gone
    del document["cells"]["homer/cube/seed1"]
    (out / "paper.json").write_text(json.dumps(document))
    shutil.rmtree(tmp_path / "runs" / "cube" / "dense_all_steps_seed1")
    assert main([*argv, "--train-seeds", "0,1"]) == 0
    assert trained == ["dense_all_steps_seed1"]
    assert ("HoMeR", "cube", 4) in evaluated and ("HoMeR (no retries)", "cube", 0) not in evaluated

    # one seed: the seed-0 cells and runs of the two-seed benchmark, and the table without per-seed figures
    trained.clear()
    evaluated.clear()
    capsys.readouterr()
    assert main(argv) == 0
    assert trained == [] and evaluated == []
    assert re.search(r"\| HoMeR \| [01]/1 \| 18/20 \|", capsys.readouterr().out)

    # other training settings on existing run folders: refused (exit 2) without --retrain
    assert main([*argv, "--steps", "3"]) == 2
    assert "trained with other settings" in capsys.readouterr().err
    assert main([*argv, "--steps", "3", "--methods", "homer", "--retrain"]) == 0
    assert sorted(trained) == ["dense", "keypose"]


@pytest.mark.slow
@pytest.mark.skipif(not HAS_BASE_ARM, reason="homer collect has no --control base_arm yet")
def test_the_base_arm_methods_train_on_decoupled_demonstrations_and_evaluate(tmp_path, monkeypatch) -> None:
    from homer_policy.data.store import open_dataset

    trained, evaluated = _calls(monkeypatch)
    argv = ["benchmark", "paper", *folders(tmp_path), *TINY, "--tasks", "cube", "--methods", "dp_ba,homer_ba"]
    assert main(argv) == 0
    assert sorted(trained) == ["dense_all_steps_base_arm", "dense_base_arm", "keypose_base_arm"]
    assert sorted(evaluated) == [("DP (B+A)", "cube", 4), ("HoMeR (B+A)", "cube", 4)]
    assert [e.seed for e in open_dataset(tmp_path / "data" / "cube_base_arm")] == [0, 1]
    assert not (tmp_path / "data" / "cube").exists()
    document = json.loads((tmp_path / "out" / "paper.json").read_text())
    assert document["runs"]["cube/dense_all_steps_base_arm"]["step"] == 4
    assert all(cell["errors"] == 0 for cell in document["cells"].values())


def test_generalization_trains_a_run_folder_per_training_seed_and_reports_their_mean(tmp_path) -> None:
    from homer.clients.benchmark import generalization, settings

    argv = ["benchmark", "generalization", *folders(tmp_path), "--train-seeds", "0,2", "--methods", "homer"]
    config = settings.config_from_namespace(build_parser().parse_args(argv))
    data = info(tmp_path / "data")
    assert settings.train_config("keypose", config, data).run.out == tmp_path / "runs" / "keypose"
    second = settings.train_config("keypose", config, data, seed=2)
    assert second.run.out == tmp_path / "runs" / "keypose_seed2" and second.run.seed == 2
    cells = {
        generalization.cell_name("homer", v, s): {"successes": k, "errors": 0}
        for v in settings.VARIANTS
        for s, k in ((0, 17), (2, 20))
    }
    assert set(cells) >= {"homer/cube", "homer/cube/seed2"}
    text = markdown(generalization.build_table(config, {"cells": cells}), "t", "d")
    assert "| HoMeR | 18.5/20 (17, 20) |" in text
