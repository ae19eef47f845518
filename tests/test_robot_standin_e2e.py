"""``homer run`` end to end on the stand-in robot: the real robot's whole path, with the MuJoCo TidyBot++
behind tidybot2's servers and its rendered cameras."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")


import pytest
from homer.clients.robot.run import parse_config, run
from homer.services.launcher import launch_services
from homer_client.channel import ServiceError
from homer_client.wbc import WbcClient

from homer_policy.data.store import open_dataset
from homer_robot import tidybot
from tests.robot_stack import SHIPPED_POLICY, assert_held, run_arguments, standin_robot


@pytest.mark.slow
def test_homer_run_drives_the_stand_in_robot_with_the_shipped_policy_and_leaves_it_held(tmp_path, monkeypatch) -> None:
    """The whole real path: stand-in base/arm servers and cameras, ``homer wbc serve --robot tidybot``,
    the policy server with ``cube_cond_cpu``, the colour keypoint server, and ``homer run``."""
    monkeypatch.setenv(tidybot.AUTHKEY_ENV, "standin-e2e")
    with standin_robot("cube") as standin:
        policy = ["--policy", str(SHIPPED_POLICY), "--threads", "1"]
        with launch_services(policy, wbc_arguments=standin.wbc_arguments()) as services:
            argv = run_arguments(
                standin, services.address("wbc"), services.address("policy"), services.address("keypoints"), 40
            )
            report = run(parse_config([*argv, "--out", str(tmp_path / "data")]))
            assert report.error == "" and report.ended in ("max_steps", "terminated") and report.held
            assert report.steps >= 1 and report.salient_points  # HoMeR-Cond asked the keypoint server
            with WbcClient(services.address("wbc")) as wbc:  # held: Track is refused until the next episode
                with pytest.raises(ServiceError, match="stopped by Stop"):
                    wbc.track(report.episode_id, [0.5, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], 0.0)
            assert_held(standin, duration_s=0.3, atol=1e-3)  # the arm and base stay where they were held
        assert open_dataset(tmp_path / "data").episode(0).num_steps == report.steps
