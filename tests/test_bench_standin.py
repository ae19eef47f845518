"""``homer bench standin``: the stand-in's success test is the simulator's, and the bench prints one
JSON object with both paths' outcomes and its provenance."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import json

import mujoco
import pytest
from homer.clients.robot.standin import Arm
from homer.clients.robot.standin_sim import SimRobot
from homer.clients.sim.tasks.cubes import LIFT_HEIGHT_M

from homer.cli import main


def test_the_stand_in_reports_success_exactly_when_the_simulators_test_holds_the_cube_lifted() -> None:
    robot = SimRobot("cube", seed=3)
    try:
        arm = Arm(robot, {"kind": None})
        assert not arm.task_success()  # the cube starts on the floor
        with robot.lock:  # held aloft while the physics thread waits
            joint = robot.model.body(robot.task.target_body).jntadr[0]
            address = robot.model.jnt_qposadr[joint]
            robot.data.qpos[address + 2] = LIFT_HEIGHT_M + 0.1
            mujoco.mj_forward(robot.model, robot.data)
            assert arm.task_success() and robot.task.success(robot.model, robot.data)
    finally:
        robot.close()


@pytest.mark.slow
def test_homer_bench_standin_prints_one_json_object_with_both_paths_on_the_same_seeds(monkeypatch, capfd) -> None:
    monkeypatch.delenv("HOMER_RPC_AUTHKEY", raising=False)  # the bench makes one for its own servers
    assert main(["bench", "standin", "--episodes", "1", "--seed-start", "7", "--max-steps", "5"]) == 0
    printed = capfd.readouterr().out
    result = json.loads(printed)
    assert result["max_steps"] == 5 and result["seeds"] == [7, 7]
    (episode,) = result["standin"]["per_episode"]
    assert episode["seed"] == 7 and 1 <= episode["steps"] <= 5 and episode["held"] and not episode["error"]
    assert result["standin"]["successes"] == int(episode["success"])
    (evaluated,) = result["eval"]["per_episode"]
    assert evaluated["seed"] == 7 and result["eval"]["episodes"] == 1
    provenance = result["provenance"]
    assert provenance["date"] and provenance["cpu_model"] and "mujoco" in provenance and "git_commit" in provenance
