"""``homer breakdown``: the factors' geometry, merging result files, bad input, the plot."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import mujoco
import numpy as np
import pytest
from homer.clients.breakdown import breakdown, episode_factors, load_groups, long_axis_to_closing_rad
from homer.clients.evaluation.results import EpisodeResult, summarize, write_results
from homer.clients.sim.tasks import make_task

from homer.cli import main


@pytest.mark.parametrize(
    ("xy", "yaw_rad", "expected_deg"),
    [
        ((1.0, 0.0), 0.0, 90.0),  # reach along +x, closing along y; long axis along x: across the narrow side
        ((1.0, 0.0), math.pi / 2, 0.0),  # long axis along y: the closing axis runs along it
        ((0.0, 1.0), 0.0, 0.0),  # reach along +y, closing along x = the long axis
        ((1.0, 1.0), math.pi / 4, 90.0),  # long axis along the reach
        ((1.0, 0.0), math.pi / 6, 60.0),
        ((1.0, 0.0), -math.pi / 6, 60.0),  # the sign of the turn does not matter
        ((1.0, 0.0), math.pi + math.pi / 6, 60.0),  # nor a half turn of the box
    ],
)
def test_long_axis_to_closing_angle(xy: tuple[float, float], yaw_rad: float, expected_deg: float) -> None:
    angle = long_axis_to_closing_rad([0.04, 0.02, 0.02], list(xy), yaw_rad)
    assert angle is not None and math.degrees(angle) == pytest.approx(expected_deg, abs=1e-9)


def test_a_box_longer_in_local_y_uses_that_axis() -> None:
    # local y is the long one: yaw 0 puts it along world y, across the reach along +x
    angle = long_axis_to_closing_rad([0.02, 0.04, 0.02], [1.0, 0.0], 0.0)
    assert angle is not None and math.degrees(angle) == pytest.approx(0.0, abs=1e-9)


def test_a_square_box_has_no_long_axis() -> None:
    assert long_axis_to_closing_rad([0.02, 0.02, 0.02], [1.0, 0.0], 0.3) is None


def sampled_scene(task_name: str, seed: int, **options: object) -> dict:
    """``Task.describe()`` of a really sampled scene, as ``homer eval`` records it."""
    task = make_task(task_name, **options)
    task.build_scene(mujoco.MjSpec(), np.random.default_rng(seed))
    return task.describe()


def episode(seed: int, success: bool, scene: dict, offset_m: float | None = 0.025, regrasps: int = 0) -> EpisodeResult:
    return EpisodeResult(
        seed=seed,
        success=success,
        steps=10,
        terminated_by_policy=False,
        decisions=2,
        dense_start_offset_m=offset_m,
        scene=scene,
        regrasps=regrasps,
    )


def test_factors_of_a_sampled_box_scene() -> None:
    scene = sampled_scene("cube_size", 3)
    box = scene["objects"][0]
    factors = episode_factors(asdict(episode(3, True, scene)))
    hx, hy, hz = box["size"]
    assert factors["long_side_cm"] == pytest.approx(200 * max(hx, hy))
    assert factors["width_cm"] == pytest.approx(200 * min(hx, hy))
    assert factors["height_cm"] == pytest.approx(200 * hz)
    assert 0.0 <= factors["long_axis_to_closing_deg"] <= 90.0
    assert factors["dense_start_offset_cm"] == pytest.approx(2.5)


def test_the_cube_has_no_orientation_factor_and_a_distractor_scene_uses_its_target() -> None:
    cube = episode_factors(asdict(episode(0, True, sampled_scene("cube", 0), offset_m=None)))
    assert cube["long_side_cm"] == pytest.approx(4.0) and cube["height_cm"] == pytest.approx(4.0)
    assert cube["long_axis_to_closing_deg"] is None and cube["dense_start_offset_cm"] is None
    scene = sampled_scene("cube_specified", 1, target="red")
    assert len(scene["objects"]) > 1
    red = next(o for o in scene["objects"] if o["body"] == scene["target_body"])
    factors = episode_factors(asdict(episode(1, True, scene)))
    assert factors["long_side_cm"] == pytest.approx(200 * max(red["size"][:2]))


def write_eval(folder: Path, task: str, label: str, results: list[EpisodeResult]) -> str:
    return str(write_results([summarize(task, label, results)], str(folder)))


def test_files_of_one_policy_merge_and_bins_count_them(tmp_path: Path) -> None:
    scenes = {seed: sampled_scene("cube_size", seed) for seed in range(6)}
    first = write_eval(tmp_path / "a", "cube_size", "HoMeR-Cond", [episode(s, s % 2 == 0, scenes[s]) for s in range(3)])
    second = write_eval(
        tmp_path / "b", "cube_size", "HoMeR-Cond", [episode(s, s % 2 == 0, scenes[s]) for s in range(3, 6)]
    )
    document = breakdown(load_groups([first, second]))
    (group,) = document["groups"]
    assert (group["episodes"], group["successes"], group["seeds"]) == (6, 3, [[0, 5]])
    assert [f["seed"] for f in group["failures"]] == [1, 3, 5]
    for factor in ("long_side_cm", "width_cm", "height_cm", "long_axis_to_closing_deg", "dense_start_offset_cm"):
        bins = group["factors"][factor]["bins"]
        counted = sum(b["episodes"] for b in bins) + group["factors"][factor]["outside_bins"]
        assert counted == 6, factor
        assert sum(b["successes"] for b in bins) <= 3
    # every offset is 2.5 cm: one bin holds all six
    assert [b["episodes"] for b in group["factors"]["dense_start_offset_cm"]["bins"]] == [0, 0, 6, 0, 0]


def test_the_benchmark_file_is_read_per_method(tmp_path: Path) -> None:
    scene = sampled_scene("cube_size", 0)
    cells = {
        f"{method}/size": {
            "method": method,
            "variant": "size",
            "task": "cube_size",
            "results": [asdict(episode(100000, ok, scene))],
        }
        for method, ok in (("homer", False), ("homer_cond", True))
    }
    path = tmp_path / "generalization.json"
    path.write_text(json.dumps({"cells": cells}))
    groups = load_groups([str(path)])
    assert sorted(groups) == [("cube_size", "homer"), ("cube_size", "homer_cond")]
    assert [e.success for e in groups[("cube_size", "homer_cond")]] == [True]


def test_the_paper_benchmark_file_is_read_per_row_and_training_seed(tmp_path: Path) -> None:
    scene = sampled_scene("cube", 0)
    cells = {
        f"{row}/cube/seed{seed}": {
            "method": "homer",  # both rows run the HoMeR method, one without retries
            "row": row,
            "task": "cube",
            "seed": seed,
            "results": [asdict(episode(100000, row == "homer", scene))],
        }
        for row in ("homer", "homer_no_retries")
        for seed in (0, 1)
    }
    path = tmp_path / "paper.json"
    path.write_text(json.dumps({"cells": cells}))
    groups = load_groups([str(path)])
    assert sorted(groups) == [
        ("cube", "homer, training seed 0"),
        ("cube", "homer, training seed 1"),
        ("cube", "homer_no_retries, training seed 0"),
        ("cube", "homer_no_retries, training seed 1"),
    ]
    assert [e.success for e in groups[("cube", "homer_no_retries, training seed 1")]] == [False]


def test_overlapping_files_are_refused(tmp_path: Path) -> None:
    scene = sampled_scene("cube_size", 0)
    first = write_eval(tmp_path / "a", "cube_size", "HoMeR", [episode(7, True, scene)])
    second = write_eval(tmp_path / "b", "cube_size", "HoMeR", [episode(7, False, scene)])
    with pytest.raises(ValueError, match="seed 7 of HoMeR on cube_size is already in an earlier file"):
        load_groups([first, second])


def test_cli_prints_json_and_writes_the_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = [episode(s, s != 2, sampled_scene("cube_size", s)) for s in range(4)]
    path = write_eval(tmp_path, "cube_size", "HoMeR-Cond", results)
    png = tmp_path / "plots" / "breakdown.png"
    assert main(["breakdown", path, "--plot", str(png), "--compact"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["groups"][0]["successes"] == 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "no such file"),
        ("{not json", "not JSON"),
        ('{"cells": 3}', "neither homer eval's results.json"),
        ('[{"task": "cube"}]', "neither homer eval's results.json"),
    ],
)
def test_cli_bad_input_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str | None, message: str
) -> None:
    path = tmp_path / "results.json"
    if content is not None:
        path.write_text(content)
    assert main(["breakdown", str(path)]) == 2
    assert message in capsys.readouterr().err


def test_episodes_are_counted_by_regrasps_and_older_files_without_them_left_out(tmp_path: Path) -> None:
    scene = sampled_scene("cube_size", 0)
    new = write_eval(
        tmp_path / "a",
        "cube_size",
        "p",
        [
            episode(0, True, scene),
            episode(1, True, scene, regrasps=2),
            episode(2, False, scene, regrasps=4),
            episode(3, True, scene, regrasps=2),
        ],
    )
    old_path = Path(write_eval(tmp_path / "b", "cube_size", "p", [episode(4, False, scene)]))
    old = json.loads(old_path.read_text())
    del old[0]["results"][0]["regrasps"]  # written before EpisodeResult had the field
    old_path.write_text(json.dumps(old))
    (group,) = breakdown(load_groups([new, str(old_path)]))["groups"]
    assert group["episodes"] == 5
    assert group["regrasps"] == [
        {"regrasps": 0, "episodes": 1, "successes": 1},
        {"regrasps": 2, "episodes": 2, "successes": 2},
        {"regrasps": 4, "episodes": 1, "successes": 0},
    ]
