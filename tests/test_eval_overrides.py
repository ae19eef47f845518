"""``homer eval --execute-steps / --inference-samples``: a checkpoint's inference settings, overridden."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses

import pytest
from homer.clients.evaluate import evaluate
from homer.clients.evaluation import runner
from homer.clients.evaluation.config import EvalConfig, parse_config

from homer.cli import main
from homer_policy.checkpoint import load_policy
from tests.tiny_policies import save_tiny_policies


def eval_args(*argv: str) -> EvalConfig:
    """The config ``homer eval <argv>`` runs."""
    return parse_config(argv)


@pytest.fixture
def agent_configs(monkeypatch) -> list:
    """The ``AgentConfig`` of every agent ``evaluate`` builds, in order."""
    configs = []

    class Recording(runner.HybridAgent):
        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            configs.append(self.config)

    monkeypatch.setattr(runner, "HybridAgent", Recording)
    return configs


def test_set_inference_replaces_the_settings_and_validates_them(tmp_path) -> None:
    dense = load_policy(save_tiny_policies(tmp_path / "run") / "dense")
    before = dense.config
    dense.set_inference(execute_steps=2, inference_samples=3)
    assert (dense.config.execute_steps, dense.config.inference_samples) == (2, 3)
    assert dense.model.config is dense.config  # the sampler reads the model's copy
    assert dense.config == dataclasses.replace(before, execute_steps=2, inference_samples=3)
    dense.set_inference()  # nothing given: nothing changes
    assert dense.config.execute_steps == 2
    with pytest.raises(ValueError, match="execute_steps must be in"):
        dense.set_inference(execute_steps=99)
    with pytest.raises(ValueError, match="inference_samples must be >= 1"):
        dense.set_inference(inference_samples=0)


def test_eval_executes_the_overridden_number_of_steps_per_chunk(tmp_path) -> None:
    run = save_tiny_policies(tmp_path / "run")
    # --regrasps 0: the tiny policy closes on nothing, and a back-off would cut a chunk short
    common = [
        "--task",
        "cube",
        "--episodes",
        "1",
        "--max-steps",
        "6",
        "--policy",
        str(run),
        "--dense-only",
        "--regrasps",
        "0",
    ]
    default = evaluate(eval_args(*common))[0].results[0]
    overridden = evaluate(eval_args(*common, "--execute-steps", "2", "--inference-samples", "2"))[0].results[0]
    assert default.steps == overridden.steps == 6
    assert default.decisions == 1 and overridden.decisions == 3  # 6 steps: one 8-step chunk, or three of 2


def test_overrides_are_refused_with_remote_and_bad_values_exit_2(tmp_path, capsys) -> None:
    run = save_tiny_policies(tmp_path / "run")
    with pytest.raises(ValueError, match="--inference-samples: in-process only"):
        evaluate(eval_args("--task", "cube", "--remote", "--inference-samples", "4"))
    assert main(["eval", "--task", "cube", "--episodes", "1", "--policy", str(run), "--execute-steps", "0"]) == 2
    assert "execute_steps must be in" in capsys.readouterr().err


def test_regrasps_must_be_a_whole_number_and_reach_the_agent(tmp_path, capsys, agent_configs) -> None:
    import homer_policy.agent

    for bad in ("-1", "two", "1.5"):
        with pytest.raises(SystemExit):
            eval_args("--task", "cube", "--regrasps", bad)
        assert "expected a whole number >= 0" in capsys.readouterr().err
    run = save_tiny_policies(tmp_path / "run")
    for flag, expected in (
        ([], homer_policy.agent.AgentConfig.regrasps),
        (["--regrasps", "0"], 0),
        (["--regrasps", "5"], 5),
    ):
        result = evaluate(
            eval_args(
                "--task", "cube", "--episodes", "1", "--max-steps", "3", "--policy", str(run), "--dense-only", *flag
            )
        )[0].results[0]
        assert agent_configs[-1].regrasps == expected and result.steps == 3


def test_agent_flags_are_checked_and_reach_the_agent(tmp_path, capsys, agent_configs) -> None:
    import math

    import homer_policy.agent

    for bad in ("0", "-0.1", "far", "nan"):
        with pytest.raises(SystemExit):
            eval_args("--task", "cube", "--max-target-lead-m", bad)
        assert "distance in metres > 0 or 'none'" in capsys.readouterr().err
    for bad in ("ninety", "inf"):
        with pytest.raises(SystemExit):
            eval_args("--task", "cube", "--regrasp-turn-deg", bad)
        assert "expected a" in capsys.readouterr().err
    run = save_tiny_policies(tmp_path / "run")
    default = homer_policy.agent.AgentConfig()
    for flag, lead, turn in (
        ([], default.max_target_lead_m, default.regrasp_turn_deg),
        (["--max-target-lead-m", "none"], None, default.regrasp_turn_deg),
        (["--max-target-lead-m", "0.03", "--regrasp-turn-deg", "0"], 0.03, 0.0),
        (["--regrasp-turn-deg", "45", "--no-regrasp-from-start"], default.max_target_lead_m, 45.0),
    ):
        evaluate(
            eval_args(
                "--task", "cube", "--episodes", "1", "--max-steps", "2", "--policy", str(run), "--dense-only", *flag
            )
        )
        assert agent_configs[-1].max_target_lead_m == lead and agent_configs[-1].regrasp_turn_deg == turn
        assert agent_configs[-1].regrasp_turn_rad == pytest.approx(math.radians(turn))  # what the agent turns
        assert agent_configs[-1].regrasp_from_start == ("--no-regrasp-from-start" not in flag)
