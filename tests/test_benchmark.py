"""``homer benchmark generalization`` at tiny scale: real collection, real training steps, real episodes."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
import zarr
from homer.clients.benchmark import demos, settings, training
from homer.clients.benchmark import generalization as gen
from homer.clients.benchmark.report import Table, markdown

from homer.cli import build_parser, main

TINY = [
    "--demos",
    "2",
    "--episodes",
    "1",
    "--max-steps",
    "20",
    "--steps",
    "2",
    "--train-batch-size",
    "2",
    "--train-workers",
    "0",
    "--image-size",
    "64",
]


def exit_code(argv: list[str]) -> int:
    """``homer`` exit code, whether argparse exits or the command returns."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def folders(tmp_path: Path) -> list[str]:
    return ["--data", str(tmp_path / "data"), "--runs", str(tmp_path / "runs"), "--out", str(tmp_path / "out")]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--methods", "dp,foo"], "unknown method 'foo'"),
        (["--methods", ","], "unknown method"),
        (["--variants", "cube,sphere"], "unknown variant 'sphere'"),
        (["--episodes", "0"], "expected a whole number >= 1, got 0"),
        (["--demos", "two"], "expected a whole number"),
        (["--seed-start", "10"], "below the held-out evaluation seeds"),
        (["--no-collect"], "--no-collect forbids collecting"),
        (["--reuse", "--retrain"], "not allowed with argument"),
        (["--train-workers", "-1"], "--train-workers must be >= 0"),
        (["--regrasps", "-1"], "expected a whole number >= 0"),
        (["--max-target-lead-m", "0"], "distance in metres > 0 or 'none'"),
        (["--cells-from", "nowhere"], "--cells-from nowhere: there is no generalization.json in it"),
    ],
)
def test_bad_input_exits_2(tmp_path, capsys, extra, message) -> None:
    assert exit_code(["benchmark", "generalization", *folders(tmp_path), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "runs").exists()


def test_data_that_is_not_a_dataset_exits_2(tmp_path, capsys) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "notes.txt").write_text("not a dataset")
    assert exit_code(["benchmark", "generalization", *folders(tmp_path)]) == 2
    assert "is not a HoMeR dataset" in capsys.readouterr().err


def test_a_run_folder_is_identified_by_its_train_config_without_how_it_runs(tmp_path) -> None:
    config = settings.config_from_namespace(
        build_parser().parse_args(["benchmark", "generalization", *folders(tmp_path)])
    )
    data = demos.DataInfo(path=tmp_path / "data", episodes=20, image_size=64, seeds=list(range(20)))
    train = settings.train_config("keypose_cond_noaugs", config, data)
    assert train.cond and not train.augmentations and train.run.episodes == tuple(range(config.demos))
    identity = training.train_identity(train)
    faster = dataclasses.replace(train, run=dataclasses.replace(train.run, threads=7, num_workers=3, resume=True))
    assert training.train_identity(faster) == identity
    longer = dataclasses.replace(train, run=dataclasses.replace(train.run, steps=99))
    assert training.train_identity(longer) != identity

    run_dir = tmp_path / "runs" / "keypose_cond_noaugs"
    run_dir.mkdir(parents=True)
    (run_dir / training.STAMP_FILE).write_text(json.dumps({"train_argv": ["keypose"], "data": "d", "seeds": []}))
    state, why = training.run_state(run_dir, {"train": identity}, train)
    assert state == "other" and "homer train arguments" in why


def test_a_run_is_not_reused_once_its_demonstrations_are_recorded_again(tmp_path) -> None:
    data = tmp_path / "data"
    first = demos.ensure_data(data, "cube", 1, image_size=32, no_collect=False)
    assert len(first.fingerprint) == 64
    assert demos.ensure_data(data, "cube", 1, image_size=32, no_collect=True).fingerprint == first.fingerprint

    config = settings.config_from_namespace(
        build_parser().parse_args(["benchmark", "generalization", *folders(tmp_path), "--demos", "1"])
    )
    train = settings.train_config("keypose", config, first)
    run_dir = tmp_path / "runs" / "keypose"
    run_dir.mkdir(parents=True)
    (run_dir / training.STAMP_FILE).write_text(json.dumps(training.run_stamp(train, first)))

    # the same seed recorded again with one other gripper command (a changed expert, say)
    gripper = zarr.open_group(str(data), mode="r+")["episodes/ep_000000/action/gripper"]
    gripper[0] = 1.0 - gripper[0]
    again = demos.ensure_data(data, "cube", 1, image_size=32, no_collect=True)
    assert again.seeds == first.seeds and again.fingerprint != first.fingerprint
    state, why = training.run_state(run_dir, training.run_stamp(train, again), train)
    assert state == "other" and "data_sha256" in why


def test_goal_is_one_above_the_best_paper_figure_and_scales_with_episodes() -> None:
    paper = {m.name: dict(zip(settings.VARIANTS, m.paper)) for m in settings.METHODS.values()}
    for variant in settings.VARIANTS:
        assert settings.GOAL[variant] == max(row[variant] for row in paper.values()) + 1
    methods = [(m.name, m.label) for m in settings.METHODS.values()]
    variants = [(v.name, v.label) for v in settings.VARIANTS.values()]
    measured = {"homer_cond": {"cube": 19, "cube_size": 16, "cube_distractor": 20, "cube_specified_red": 17}}
    table = Table(methods, variants, 20, measured, paper, 20, "homer_cond", settings.GOAL)
    assert [table.goal_met(v) for v in settings.VARIANTS] == [True, False, True, True]
    assert [table.needed(v) for v in settings.VARIANTS] == [19, 17, 16, 17]
    assert (
        table.goal_met("cube") is True
        and Table(methods, variants, 20, {}, paper, 20, "homer_cond", settings.GOAL).goal_met("cube") is None
    )
    ten = Table(methods, variants, 10, {}, paper, 20, "homer_cond", settings.GOAL)
    assert [ten.needed(v) for v in settings.VARIANTS] == [10, 9, 8, 9]  # k/10 >= g/20
    text = markdown(table, "t", "d")
    assert "| met? | **met** | not met | **met** | **met** |" in text
    assert "| HoMeR-Cond (paper) | 16/20 | 14/20 | 15/20 | 16/20 |" in text


def _table_rows(text: str, section: str) -> list[list[str]]:
    """The body rows of the markdown table under the ``## <section>`` heading."""
    block = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in block.splitlines() if line.startswith("|")]
    return [[cell.strip() for cell in row.strip("|").split("|")] for row in rows]


@pytest.fixture
def server_thread_count():
    """torch's thread count here set to a fresh process's default, the count of the policy
    server that ``--remote`` starts (``homer policy serve`` without ``--threads``), so that the
    in-process cells and the remote one round their float reductions alike; restored after."""
    fresh = subprocess.run(
        [sys.executable, "-c", "import torch; print(torch.get_num_threads())"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    before = torch.get_num_threads()
    torch.set_num_threads(int(fresh.stdout))
    yield int(fresh.stdout)
    torch.set_num_threads(before)


@pytest.mark.slow
def test_tiny_benchmark_end_to_end_with_cache_resume_and_retrain(
    tmp_path, monkeypatch, capsys, server_thread_count
) -> None:
    from PIL import Image

    calls: list[tuple[str, str | None, str]] = []
    real_evaluate = gen.evaluate

    def counting_evaluate(config):
        calls.append((config.task, config.target, config.salient_point))
        return real_evaluate(config)

    monkeypatch.setattr(gen, "evaluate", counting_evaluate)

    def parse(argv: list[str]) -> settings.GeneralizationConfig:
        return settings.config_from_namespace(build_parser().parse_args(argv))

    # one demonstration first, so that the benchmark has to append the second (seed 1)
    one = parse(["benchmark", "generalization", *folders(tmp_path), *TINY, "--demos", "1"])
    assert settings.ensure_data(one).seeds == [0]

    argv = ["benchmark", "generalization", *folders(tmp_path), *TINY]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "out"
    assert len(calls) == 16
    assert ("cube_specified", "red", "keypoints") in calls and ("cube", None, "none") in calls

    # markdown: methods x variants, cells k/1, the paper's rows and the goal row
    text = (out / "generalization.md").read_text()
    assert text.strip() in printed
    rows = _table_rows(text, "This run")
    labels = [v.label for v in settings.VARIANTS.values()]
    assert rows[0] == ["method", *labels]
    assert [r[0] for r in rows[2:]] == [m.label for m in settings.METHODS.values()]
    assert all(re.fullmatch(r"[01]/1", cell) for r in rows[2:] for cell in r[1:])
    paper_rows = _table_rows(text, "Paper")
    assert paper_rows[2] == ["DP (WBC) (paper)", "9/20", "6/20", "9/20", "6/20"]
    assert paper_rows[5] == ["HoMeR-Cond (paper)", "16/20", "14/20", "15/20", "16/20"]
    goal_rows = _table_rows(text, "Goal")
    assert goal_rows[-1][0] == "met?" and len(goal_rows[-1]) == 5

    # JSON: every cell with its per-episode results on the held-out seed
    document = json.loads((out / "generalization.json").read_text())
    assert document["settings"]["train_seeds"] == [0, 1]
    assert set(document["runs"]) == {"dense", "dense_all_steps", "keypose", "keypose_cond_noaugs", "keypose_cond"}
    assert all(run["step"] == 2 for run in document["runs"].values())
    cells = document["cells"]
    assert set(cells) == {f"{m}/{v}" for m in settings.METHODS for v in settings.VARIANTS}
    for cell in cells.values():
        assert cell["episodes"] == 1 and len(cell["results"]) == 1
        result = cell["results"][0]
        assert cell["errors"] == 0 and result["error"] == "", result["error"]
        assert cell["software"]["mujoco"] and "torch_threads" in cell["software"]
        assert result["seed"] == 100_000 and result["steps"] <= 20
        assert cell["successes"] == int(result["success"])
    red = cells["homer_cond/cube_specified_red"]
    assert red["prompt"] == "red cube" and cells["homer_cond/cube"]["prompt"] == "green cube"
    # the colour backend pointed at the red cube (the first decision comes before anything moves)
    first_point = np.array(red["results"][0]["salient_points"][0])
    assert np.linalg.norm(first_point - np.array(red["results"][0]["target_point_world"])) < 0.05
    assert cells["homer/cube"]["results"][0]["salient_points"] == []

    # HoMeR-Cond trained on the colour backend's points, which the benchmark stored in the data first
    from homer_policy.data.store import open_dataset

    stamp = json.loads((tmp_path / "runs" / "keypose_cond" / training.STAMP_FILE).read_text())
    assert stamp["prompted_points"] == "color"
    assert "prompted_points" not in json.loads((tmp_path / "runs" / "keypose" / training.STAMP_FILE).read_text())
    assert {ep.group_attrs("keypoints")["backend"] for ep in open_dataset(tmp_path / "data")} == {"color"}

    # PNG: a real, non-blank image
    with Image.open(out / "generalization.png") as image:
        assert image.format == "PNG" and image.size[0] >= 800 and image.size[1] >= 400
        assert np.asarray(image.convert("L")).std() > 5

    # rerun: every run and every cell reused
    weights = {run: (tmp_path / "runs" / run / "model.safetensors").stat().st_mtime_ns for run in document["runs"]}
    calls.clear()
    assert main(argv) == 0
    assert calls == []
    assert {run: (tmp_path / "runs" / run / "model.safetensors").stat().st_mtime_ns for run in weights} == weights

    # a checkpoint saved before a config field existed (the field at its default) is still reused
    config_path = tmp_path / "runs" / "keypose" / "config.json"
    meta = json.loads(config_path.read_text())
    del meta["model_config"]["cond_hue_rotation_prob"]
    config_path.write_text(json.dumps(meta))
    assert main(argv) == 0
    assert calls == []
    assert (tmp_path / "runs" / "keypose" / "model.safetensors").stat().st_mtime_ns == weights["keypose"]

    # an inference setting edited in a checkpoint's config: not the preset's model, so refused
    dense_config_path = tmp_path / "runs" / "dense" / "config.json"
    saved_config = dense_config_path.read_text()
    meta = json.loads(saved_config)
    meta["model_config"]["inference_samples"] = 2
    dense_config_path.write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(argv) == 2
    assert "another preset or model configuration" in capsys.readouterr().err
    assert calls == []
    dense_config_path.write_text(saved_config)

    # an interrupted benchmark: only the missing cell is evaluated again
    del document["cells"]["homer_cond/cube_specified_red"]
    (out / "generalization.json").write_text(json.dumps(document))
    assert main(argv) == 0
    assert calls == [("cube_specified", "red", "keypoints")]
    assert "homer_cond/cube_specified_red" in json.loads((out / "generalization.json").read_text())["cells"]

    # a cell another folder evaluated with equal settings (--cells-from): taken, not evaluated again
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(out / "generalization.json", other / "generalization.json")
    taken = json.loads((other / "generalization.json").read_text())["cells"]["homer/cube_size"]
    del document["cells"]["homer/cube_size"]
    (out / "generalization.json").write_text(json.dumps(document))
    calls.clear()
    assert main([*argv, "--cells-from", str(other)]) == 0
    assert calls == []
    assert json.loads((out / "generalization.json").read_text())["cells"]["homer/cube_size"] == taken

    # --remote: the same cell through real WBC and keypoint servers and a policy server of its own
    # (at the thread count this process runs at: a dense chunk differs by ~1e-7 between counts,
    # which the closed loop would carry into the later steps and salient points)
    # ... annotating the demonstrations through that keypoint server too (its points are the
    # in-process ones, so the Cond run is reused)
    from homer.clients.keypoints.annotate import ANNOTATION_GROUP
    from homer.services.launcher import launch_services

    from homer_policy.data.readers import PROMPTED_POINT_KEY
    from homer_policy.data.store import open_dataset

    in_process = {ep.name: np.asarray(ep[PROMPTED_POINT_KEY][:]) for ep in open_dataset(tmp_path / "data")}
    for name in in_process:
        shutil.rmtree(tmp_path / "data" / "episodes" / name / ANNOTATION_GROUP)
    with launch_services(None, token="bench-token") as services:
        remote_argv = [
            *argv[:2],
            "--data",
            str(tmp_path / "data"),
            "--runs",
            str(tmp_path / "runs"),
            "--out",
            str(tmp_path / "out_remote"),
            *TINY,
            "--methods",
            "homer_cond",
            "--variants",
            "cube_specified_red",
            "--remote",
            "--token",
            "bench-token",
            "--wbc",
            services.address("wbc"),
            "--keypoints",
            services.address("keypoints"),
        ]
        assert main(remote_argv) == 0
        for ep in open_dataset(tmp_path / "data"):
            assert ep.group_attrs(ANNOTATION_GROUP)["server"] == services.address("keypoints")
            np.testing.assert_array_equal(np.asarray(ep[PROMPTED_POINT_KEY][:]), in_process[ep.name])
    assert (tmp_path / "runs" / "keypose_cond" / "model.safetensors").stat().st_mtime_ns == weights["keypose_cond"]
    remote = json.loads((tmp_path / "out_remote" / "generalization.json").read_text())["cells"]
    here = json.loads((out / "generalization.json").read_text())["cells"]["homer_cond/cube_specified_red"]
    assert remote["homer_cond/cube_specified_red"]["key"]["eval"]["remote"]["remote"] is True
    for field in ("steps", "success", "decisions", "salient_points"):
        assert remote["homer_cond/cube_specified_red"]["results"][0][field] == here["results"][0][field]

    # a finished run trained with train settings the preset no longer has (here its precision;
    # the argv is the same): refused without --retrain, not resumed or reused
    config_path = tmp_path / "runs" / "dense" / "config.json"
    meta = json.loads(config_path.read_text())
    saved_precision = meta["train_config"]["mixed_precision"]
    meta["train_config"]["mixed_precision"] = "fp16"
    config_path.write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(argv) == 2
    assert "other settings than the preset's now (mixed_precision)" in capsys.readouterr().err
    meta["train_config"]["mixed_precision"] = saved_precision
    config_path.write_text(json.dumps(meta))

    # other training settings on existing run folders: refused without --retrain
    capsys.readouterr()
    assert main(argv[: -len(TINY)] + [*TINY[:6], "--steps", "3", *TINY[8:]]) == 2
    assert "trained with other settings" in capsys.readouterr().err

    # an interrupted training run is resumed; --retrain trains it from scratch
    longer = parse([*argv, "--steps", "4"])
    data = settings.ensure_data(longer)
    keypose_dir = tmp_path / "runs" / "keypose"
    stamp = json.loads((keypose_dir / training.STAMP_FILE).read_text())
    stamp["train"]["run"]["steps"] = 4  # as if a 4-step run stopped at step 2
    (keypose_dir / training.STAMP_FILE).write_text(json.dumps(stamp))
    meta = json.loads((keypose_dir / "config.json").read_text())
    meta["train_config"]["steps"] = 4
    (keypose_dir / "config.json").write_text(json.dumps(meta))
    assert settings.ensure_runs(longer, data, ["keypose"])["keypose"]["step"] == 4
    assert json.loads((keypose_dir / "metrics.jsonl").read_text().splitlines()[-1])["step"] == 4
    longer = dataclasses.replace(longer, reuse=False)
    before = (keypose_dir / "model.safetensors").stat().st_mtime_ns
    assert settings.ensure_runs(longer, data, ["keypose"])["keypose"]["step"] == 4
    assert (keypose_dir / "model.safetensors").stat().st_mtime_ns != before

    # data annotated with another keypoint backend than the cells use: refused, points kept
    from homer.clients.keypoints.annotate import annotate_dataset

    annotate_dataset(str(tmp_path / "data"), lambda prompt, obs: None, "oracle", overwrite=True, progress=False)
    with pytest.raises(settings.BenchmarkError, match="from the 'oracle' keypoint backend"):
        settings.ensure_runs(longer, data, ["keypose_cond"])
    assert {ep.group_attrs("keypoints")["backend"] for ep in open_dataset(tmp_path / "data")} == {"oracle"}
