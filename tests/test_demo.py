"""`homer demo`: the real WBC server as a subprocess, the real robot in MuJoCo physics."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from homer.clients import demo
from homer.services.server import build_server
from homer.services.wbc.server import SERVICE_NAME, WholeBodyControllerServicer, add_to_server, controller_factory

from homer.cli import main
from homer_wbc.robot_model import load_robot_model

LINE = re.compile(
    r"target (\d)/4 (.+?)\s+\((\w+)\s*\) (converged in|NOT converged after) (\d+) steps; "
    r"error ([\d.]+) mm / ([\d.]+) deg; base moved ([\d.]+) m"
)


def test_homer_demo_reaches_every_target(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["demo", "--wbc-only", "--steps-per-target", "80"])
    out = capsys.readouterr().out
    assert "started the WBC server on 127.0.0.1:" in out and "stopped the WBC server" in out
    rows = LINE.findall(out)
    assert [row[1] for row in rows] == ["ahead", "arm only", "rotated", "home"], out
    for index, name, mode, outcome, steps, error_mm, error_deg, base_m in rows:
        assert outcome == "converged in", out
        assert float(error_mm) <= 2.0 and float(error_deg) <= np.rad2deg(0.02) + 0.01  # the defaults
        assert 1 <= int(steps) <= 80
    base = {row[1]: float(row[7]) for row in rows}
    assert base["ahead"] > 0.5, "a target 1.5 m ahead needs the base to drive"
    assert base["arm only"] < 1e-3, "arm-only mode must keep the base still"
    assert "4/4 targets reached" in out
    assert code == 0


def test_demo_with_too_few_steps_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    """Against an in-process server (--no-server): 2 steps cannot drive the base 1.5 m."""
    running = build_server(
        [add_to_server(WholeBodyControllerServicer(controller_factory(load_robot_model())))], [SERVICE_NAME]
    )
    try:
        code = main(["demo", "--no-server", running.address, "--steps-per-target", "2"])
    finally:
        running.stop(grace=None)
    out = capsys.readouterr().out
    assert f"using the WBC server at {running.address}" in out
    assert "target 1/4 ahead" in out and "NOT converged after 2 steps" in out
    assert code == 2


def test_demo_fails_when_there_is_no_server(capsys: pytest.CaptureFixture[str], free_port: int, monkeypatch) -> None:
    monkeypatch.setattr(demo, "SERVER_START_TIMEOUT_S", 1.0)
    code = main(["demo", "--no-server", f"127.0.0.1:{free_port}", "--steps-per-target", "1"])
    assert code == 1
    assert "a server failed" in capsys.readouterr().err


@pytest.mark.slow
def test_full_demo_through_the_three_services(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    """The README's main job: the shipped policy through WBC, keypoint and policy servers, with a video."""
    out = tmp_path / "demo"
    code = main(["demo", "--episodes", "1", "--max-steps", "40", "--out", str(out)])
    printed = capsys.readouterr().out
    for name in ("wbc", "keypoints", "policy"):
        assert f"started the {name} server on 127.0.0.1:" in printed, printed
    assert "4/4 targets reached" in printed
    assert "| cube_distractor | HoMeR-Cond (keypoints) |" in printed
    assert "stopped the services" in printed
    videos = list((out / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 10_000
    episode = json.loads((out / "results.json").read_text())[0]["results"][0]
    assert len(episode["scene"]["objects"]) == 4  # the green cube and three distractors
    # The shipped keypose hands over to the dense policy within a few centimetres of the cube.
    assert episode["dense_start_offset_m"] is not None and episode["dense_start_offset_m"] < 0.08
    assert code == 0
