"""``homer eval --handoff expert``: the task's expert brings the robot to where its demonstrations'
dense segments started, and the agent's dense policy goes on from there."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import imageio.v2 as imageio
import numpy as np
import pytest
from homer.clients.evaluate import evaluate
from homer.clients.evaluation import episode as episode_module
from homer.clients.evaluation.config import parse_config
from homer.clients.sim.collect import CollectConfig, collect
from homer_client.vocabulary import PolicyMode

from homer.cli import main
from homer_policy.data.store import open_dataset
from homer_policy.tiny import DENSE, save_dense, save_tiny_policies

SEED = 5


def steps_before_first_dense(data: Path) -> int:
    """The steps a recorded demonstration took before its first dense step."""
    modes = open_dataset(data).episode(0).modes()
    return int(np.flatnonzero(modes == PolicyMode.DENSE.label)[0])


@pytest.fixture
def first_decisions(monkeypatch) -> list:
    """The mode of each evaluated episode's agent's first decision."""
    seen: list = []
    original = episode_module.run_episode

    def recording(env, agent, *args, **kwargs):
        result = original(env, agent, *args, **kwargs)
        seen.append(agent.decisions[0]["mode"] if agent.decisions else None)
        return result

    monkeypatch.setattr(episode_module, "run_episode", recording)
    monkeypatch.setattr("homer.clients.evaluation.runner.run_episode", recording)
    return seen


@pytest.mark.parametrize("control", ["whole_body", "base_arm"])
def test_the_expert_drives_to_its_demonstrations_first_dense_step_and_the_dense_policy_goes_on(
    tmp_path, control, first_decisions
) -> None:
    data = tmp_path / "demo"
    assert (
        collect(CollectConfig(task="cube", out=data, episodes=1, seed_start=SEED, image_size=32, control=control)) == 0
    )
    if control == "whole_body":
        policy = ["--policy", str(save_tiny_policies(tmp_path / "run"))]
    else:  # DP (B+A): a 10-wide dense policy alone
        dense = save_dense(tmp_path / "dense", dataclasses.replace(DENSE, control="base_arm", action_dim=10))
        policy = ["--dense", str(dense), "--dense-only"]
    expert_steps = steps_before_first_dense(data)
    argv = ["--task", "cube", "--episodes", "1", "--seed-start", str(SEED), "--max-steps", str(expert_steps + 3)]
    argv += ["--image-size", "32", "--workers", "1"]
    videos = ["--video-dir", str(tmp_path / "videos")]
    summary = evaluate(parse_config([*argv, *policy, "--regrasps", "0", "--handoff", "expert", *videos]))[0]
    result = summary.results[0]
    assert result.expert_steps == expert_steps > 0
    assert result.steps == expert_steps + 3  # the cap counts the expert's steps too
    with imageio.get_reader(result.video) as reader:  # one frame per step, the expert's included
        assert sum(1 for _ in reader) == result.steps
    assert first_decisions == [PolicyMode.DENSE]
    assert summary.label.endswith("expert hand-off")
    # the agent's own keyposes (or DP from the start) take no expert step
    own = evaluate(parse_config([*argv, *policy, "--regrasps", "0"]))[0].results[0]
    assert own.expert_steps == 0


def test_an_unknown_handoff_exits_2_naming_the_choices(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--task", "cube", "--handoff", "oracle"])
    assert exit_info.value.code == 2
    assert "--handoff" in capsys.readouterr().err
