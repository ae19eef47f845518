"""``homer eval --remote`` through the three real services equals the in-process evaluation."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from homer.clients.evaluate import evaluate
from homer.clients.evaluation.config import EvalConfig, parse_config
from homer.clients.remote import RemoteStack
from homer.services.launcher import launch_services
from homer_client.channel import ServiceError
from homer_client.vocabulary import ControlForm

from homer.certificates import write_self_signed
from homer.cli import main
from tests.tiny_policies import save_tiny_policies

pytestmark = pytest.mark.slow


def eval_args(*argv: str) -> EvalConfig:
    """The config ``homer eval <argv>`` runs."""
    return parse_config(argv)


def _remote(config: EvalConfig) -> tuple[object, int]:
    """The remote evaluation's summary and how many solves were answered by a call sent ahead."""
    stack = RemoteStack.connect(config.remote)
    controllers = []  # one per episode's scene
    factory = stack.wbc_factory
    stack.wbc_factory = lambda model, config: controllers.append(factory(model, config)) or controllers[-1]
    try:
        summary = evaluate(config, remote=stack)[0]
    finally:
        stack.close()
    return summary, sum(c.solved_ahead for c in controllers)


def test_remote_evaluation_needs_no_local_checkpoint_and_matches_in_process(tmp_path) -> None:
    run = save_tiny_policies(tmp_path / "run")
    # The tiny policies always close the gripper (homer_policy.tiny), so every episode misses a
    # grasp; one retry, and the keypose that follows it hands over to dense mode on any CPU.
    hybrid = ["--task", "cube_distractor", "--episodes", "2", "--max-steps", "60", "--regrasps", "1"]
    dense_only = ["--task", "cube", "--episodes", "1", "--max-steps", "20", "--dense-only"]
    # Same torch thread count on both sides: float reductions differ between thread counts.
    threads = torch.get_num_threads()
    local = evaluate(eval_args(*hybrid, "--policy", str(run), "--workers", "1"))[0]  # serial, at `threads`
    local_dense = evaluate(eval_args(*dense_only, "--policy", str(run)))[0]
    with launch_services(["--policy", str(run), "--threads", str(threads)], token="e2e-token") as services:
        # The robot's side names no checkpoint: the policy server's GetInfo says the rest.
        connection = [
            "--remote",
            "--token",
            "e2e-token",
            "--wbc",
            services.address("wbc"),
            "--policy-server",
            services.address("policy"),
            "--keypoints",
            services.address("keypoints"),
        ]
        # On a keypose's way the next Solve goes out once the physics has stepped ...
        remote, solved_ahead_hybrid = _remote(eval_args(*hybrid, *connection))
        # ... and inside a dense chunk once the current one answers. The tiny dense policy hands
        # back to keypose after one action, so chunks run long only in dense-only mode.
        remote_dense, solved_ahead = _remote(eval_args(*dense_only, *connection))
    assert solved_ahead > 0 and solved_ahead_hybrid > 0
    assert local_dense.results[0].final_ee_pose_world == pytest.approx(
        remote_dense.results[0].final_ee_pose_world, abs=1e-9
    )
    assert local_dense.results[0].steps == remote_dense.results[0].steps == 20
    assert local_dense.results[0].regrasps == remote_dense.results[0].regrasps > 0
    assert local_dense.results[0].dense_start_offset_m > 0.3  # dense from the start pose, far from the cube
    assert len(local.results) == len(remote.results) == 2
    for a, b in zip(local.results, remote.results):
        assert (a.seed, a.steps, a.success, a.decisions, a.regrasps) == (
            b.seed,
            b.steps,
            b.success,
            b.decisions,
            b.regrasps,
        )
        assert a.regrasps == 1  # the agent's back-off ran through the services too
        assert a.decisions >= 3  # keypose, the back-off, keypose again, then dense
        assert a.salient_points and a.salient_points == b.salient_points  # the keypoint server's colour backend
        assert a.final_ee_pose_world == pytest.approx(b.final_ee_pose_world, abs=1e-9)
        # Where the keypose hand-off left the gripper, and the scene it was in, recorded alike.
        assert a.dense_start_offset_m is not None
        assert a.dense_start_offset_m == pytest.approx(b.dense_start_offset_m, abs=1e-9)
        assert a.scene == b.scene and {o["body"] for o in a.scene["objects"]} >= {"green_cube", "small_red_cube"}


def test_a_base_arm_policy_served_remotely_runs_the_decoupled_agent_as_in_process(tmp_path) -> None:
    run = save_tiny_policies(tmp_path / "run_base_arm", control="base_arm")
    episode = ["--task", "cube", "--episodes", "1", "--max-steps", "40", "--salient-point", "oracle"]
    threads = torch.get_num_threads()
    local = evaluate(eval_args(*episode, "--policy", str(run), "--workers", "1"))[0]
    with launch_services(["--policy", str(run), "--threads", str(threads)]) as services:
        config = eval_args(
            *episode, "--remote", "--wbc", services.address("wbc"), "--policy-server", services.address("policy")
        )
        stack = RemoteStack.connect(config.remote, keypoints=False)
        try:
            assert stack.control is ControlForm.BASE_ARM  # the policy server's GetInfo says so
            remote = evaluate(config, remote=stack)[0]
        finally:
            stack.close()
    assert local.label == remote.label == "HoMeR-Cond (B+A) (oracle)"
    (a,), (b,) = local.results, remote.results
    assert a.error == b.error == ""  # a 7-wide chunk would have stopped the decoupled agent
    assert (a.steps, a.decisions, a.success) == (b.steps, b.decisions, b.success)
    assert a.steps == 40 and a.decisions >= 3  # base keypose, dense, arm keypose at least
    assert a.final_ee_pose_world == pytest.approx(b.final_ee_pose_world, abs=1e-9)
    assert a.dense_start_offset_m is not None  # dense rows ran (10 wide: base, arm, gripper)
    assert a.dense_start_offset_m == pytest.approx(b.dense_start_offset_m, abs=1e-9)


def test_remote_evaluation_refuses_local_checkpoint_flags(tmp_path) -> None:
    for flag in ("--policy", "--keypose", "--dense"):
        with pytest.raises(ValueError, match=f"{flag}: with --remote the policy server's checkpoints decide"):
            evaluate(eval_args("--task", "cube", "--remote", flag, str(tmp_path)))


def test_remote_evaluation_over_tls_verifies_every_server_against_tls_ca(tmp_path, capsys) -> None:
    run = save_tiny_policies(tmp_path / "run")
    cert, key = write_self_signed(tmp_path / "tls")
    episode = ["--task", "cube", "--episodes", "1", "--max-steps", "3", "--retry-deadline-s", "0"]
    with launch_services(["--policy", str(run)], token="tls-token", tls=(cert, key)) as services:
        connection = ["--remote", "--token", "tls-token", "--wbc", services.address("wbc")]
        connection += ["--policy-server", services.address("policy"), "--keypoints", services.address("keypoints")]
        summary = evaluate(eval_args(*episode, *connection, "--tls-ca", str(cert)))[0]
        (result,) = summary.results
        assert result.error == "" and 1 <= result.steps <= 3
        # The same servers refuse a client that does not speak TLS ...
        with pytest.raises(ServiceError):
            RemoteStack.connect(eval_args(*episode, *connection).remote)
        # ... and a root certificate that is not there is named before anything connects.
        assert main(["eval", *episode, *connection, "--tls-ca", str(tmp_path / "missing.pem")]) == 2
        assert f"--tls-ca {tmp_path / 'missing.pem'}: no such file" in capsys.readouterr().err
