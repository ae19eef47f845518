"""``homer eval --remote`` through the three real services equals the in-process evaluation."""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from clients.evaluate import add_eval_arguments, evaluate
from clients.remote import RemoteStack
from services.launcher import launch_services
from tests.tiny_policies import save_tiny_policies

pytestmark = pytest.mark.slow


def eval_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_eval_arguments(parser)
    return parser.parse_args(list(argv))


def test_remote_evaluation_matches_in_process(tmp_path) -> None:
    run = save_tiny_policies(tmp_path / "run")
    common = ["--task", "cube_distractor", "--episodes", "2", "--max-steps", "60", "--policy", str(run)]
    # Same torch thread count on both sides: float reductions differ between thread counts.
    threads = torch.get_num_threads()
    local = evaluate(eval_args(*common))[0]
    with launch_services(["--policy", str(run), "--threads", str(threads)], token="e2e-token") as services:
        args = eval_args(
            *common, "--remote", "--token", "e2e-token",
            "--wbc", services.address("wbc"), "--policy-server", services.address("policy"),
            "--keypoints", services.address("keypoints"),
        )
        stack = RemoteStack.connect(args)
        try:
            remote = evaluate(args, remote=stack)[0]
            # Inside dense chunks the next Solve went out while the step ran (the last episode's count).
            assert stack.controller is not None and stack.controller.solved_ahead > 0
        finally:
            stack.close()
    assert len(local.results) == len(remote.results) == 2
    for a, b in zip(local.results, remote.results):
        assert (a.seed, a.steps, a.success, a.decisions) == (b.seed, b.steps, b.success, b.decisions)
        assert a.decisions >= 2  # keypose and dense decisions both happened
        assert a.salient_points and a.salient_points == b.salient_points  # the keypoint server's colour backend
        assert a.final_ee_pose_world == pytest.approx(b.final_ee_pose_world, abs=1e-9)
