"""The run configs behind ``homer eval``, ``homer benchmark generalization``, ``homer demo`` and
``homer bench serve``: an agent option is one edit (its ``AgentConfig`` field), reachable under
the same flag from the evaluation and the benchmark, and part of the benchmark's cache key."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from homer.clients.benchmark import demos, settings
from homer.clients.benchmark import generalization as gen
from homer.clients.evaluation.config import EvalConfig, parse_config

from homer.cli import build_parser
from homer.config_cli import add_config_arguments, config_from_args
from homer_policy.agent import AgentConfig


def agent_options() -> dict[str, argparse.Action]:
    """AgentConfig's command-line options by field name, as config_cli derives them."""
    parser = argparse.ArgumentParser()
    add_config_arguments(parser, AgentConfig)
    return {action.dest: action for action in parser._actions if action.dest != "help"}


def changed_flag(action: argparse.Action) -> list[str]:
    """Arguments that set the option to something other than its default."""
    flag = action.option_strings[0]
    if isinstance(action, argparse.BooleanOptionalAction):
        return [f"--no-{flag.removeprefix('--')}" if action.default else flag]
    if action.nargs == 0:  # store_true
        return [flag]
    default = action.default
    return [flag, "1" if default is None else str(default + 1)]


@functools.cache
def homer_parser() -> argparse.ArgumentParser:
    """``homer``'s command line, built once (argparse parsers parse any number of times)."""
    return build_parser()


def benchmark_config(*argv: str) -> settings.GeneralizationConfig:
    """The config ``homer benchmark generalization <argv>`` runs."""
    return settings.config_from_namespace(homer_parser().parse_args(["benchmark", "generalization", *argv]))


def eval_config(*argv: str) -> EvalConfig:
    """The config ``homer eval --task cube <argv>`` runs."""
    return config_from_args(EvalConfig, homer_parser().parse_args(["eval", "--task", "cube", *argv]))


def test_every_agent_option_is_an_eval_and_a_benchmark_option_under_the_same_flag() -> None:
    options = agent_options()
    assert {"gripper_threshold", "gripper_latch", "regrasps", "regrasp_from_start", "regrasp_turn_deg"} <= set(options)
    assert {"cameras", "execute_steps", "start_mode"}.isdisjoint(options)  # set from the policies by code
    for name, action in options.items():
        argv = changed_flag(action)
        parser = argparse.ArgumentParser()
        add_config_arguments(parser, AgentConfig)
        expected = getattr(config_from_args(AgentConfig, parser.parse_args(argv)), name)
        assert expected != getattr(AgentConfig(), name), argv
        assert getattr(eval_config(*argv).agent, name) == expected, argv
        assert getattr(parse_config(["--task", "cube", *argv]).agent, name) == expected, argv
        assert getattr(benchmark_config(*argv).agent, name) == expected, argv


def fake_runs(tmp_path: Path) -> dict[str, dict[str, Any]]:
    return {run: {"path": str(tmp_path / run), "sha256": f"sha-{run}", "step": 2} for run in settings.RUNS}


@pytest.mark.parametrize("remote", [False, True])
def test_the_benchmark_cache_key_follows_every_agent_option_and_ignores_where_the_services_are(
    tmp_path, remote
) -> None:
    data = demos.DataInfo(tmp_path / "data", 2, 64, [0, 1])
    runs = fake_runs(tmp_path)
    services = ["--remote"] if remote else []
    method, variant = settings.METHODS["homer_cond"], settings.VARIANTS["cube_specified_red"]

    def key(config: settings.GeneralizationConfig, policy_server: str = "127.0.0.1:1") -> dict[str, Any]:
        cell = gen.cell_config(method, variant, config, data, runs, policy_server if remote else None)
        return gen.cell_key(method.name, variant.name, cell, runs)

    base = key(benchmark_config(*services))
    assert key(benchmark_config(*services)) == base  # a rerun with the same settings reuses the cell
    assert base["eval"]["remote"]["remote"] is remote and base["checkpoints"]
    assert key(benchmark_config(*services, "--wbc", "10.0.0.1:1", "--timeout-s", "3"), "127.0.0.1:2") == base
    for name, action in agent_options().items():
        changed = key(benchmark_config(*services, *changed_flag(action)))
        assert changed != base, name
        assert changed["eval"]["agent"][name] != base["eval"]["agent"][name], name
    assert key(benchmark_config(*services, "--episodes", "3")) != base
    assert key(dataclasses.replace(benchmark_config(*services), salient_point="oracle")) != base


def test_a_cell_is_the_evaluation_the_method_needs(tmp_path) -> None:
    data = demos.DataInfo(tmp_path / "data", 2, 64, [0, 1])
    runs = fake_runs(tmp_path)
    config = benchmark_config("--regrasps", "0", "--max-steps", "20")
    dp = gen.cell_config(settings.METHODS["dp"], settings.VARIANTS["cube"], config, data, runs, None)
    assert dp == EvalConfig(
        task="cube",
        episodes=20,
        seed_start=100_000,
        max_steps=20,
        image_size=64,
        dense=tmp_path / "dense_all_steps",
        dense_only=True,
        salient_point="none",
        label="DP (WBC)",
        keep_going=True,
        agent=AgentConfig(regrasps=0),
    )
    remote = dataclasses.replace(config, services=dataclasses.replace(config.services, remote=True, token="t"))
    cond = gen.cell_config(
        settings.METHODS["homer_cond"], settings.VARIANTS["cube_specified_red"], remote, data, runs, "h:1"
    )
    assert (cond.task, cond.target, cond.keypose, cond.dense, cond.salient_point) == (
        "cube_specified",
        "red",
        None,
        None,
        "keypoints",
    )
    assert (cond.remote.remote, cond.remote.policy_server, cond.remote.keypoint_server_backend) == (
        True,
        "h:1",
        "color",
    )
    assert cond.remote.token == "t" and cond.remote.wbc == remote.services.wbc


@pytest.mark.parametrize(
    "command", [["eval"], ["demo"], ["benchmark", "generalization"], ["bench", "serve"]], ids=" ".join
)
def test_help_fits_on_one_screen(command, capsys, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit):
        homer_parser().parse_args([*command, "--help"])
    text = capsys.readouterr().out
    assert text.startswith(f"usage: homer {' '.join(command)}")
    assert len(text.splitlines()) <= 52, text
    assert max(len(line) for line in text.splitlines()) <= 100
