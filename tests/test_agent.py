"""The hybrid agent follows a scripted sequence of sub-policy predictions."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from homer.geometry import yaw_to_quat
from homer_policy.agent import AgentConfig, HybridAgent, apply_delta, chunk_plan

DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x: tool z pointing down


class ScriptedKeypose:
    def __init__(self, predictions: list[SimpleNamespace]) -> None:
        self.predictions = list(predictions)
        self.calls: list[np.ndarray | None] = []

    def predict(self, point_cloud, proprio, salient_point=None):
        assert point_cloud.shape == (16, 6) and proprio.shape == (8,)
        self.calls.append(salient_point)
        return self.predictions.pop(0)


class ScriptedDense:
    def __init__(self, chunks: list[SimpleNamespace]) -> None:
        self.chunks = list(chunks)
        self.calls = 0

    def predict(self, images, proprio):
        assert images.shape == (3, 8, 8, 3)
        self.calls += 1
        return self.chunks.pop(0)


def make_obs(ee_pose: np.ndarray) -> dict:
    return {
        "ee_pose_world": ee_pose,
        "gripper_opening": 0.0,
        "point_cloud": np.zeros((16, 6), np.float32),
        "rgb": {cam: np.zeros((8, 8, 3), np.uint8) for cam in ("base1", "base2", "wrist")},
    }


def run(agent: HybridAgent, start: np.ndarray, steps: int, track: bool = True) -> list:
    """Perfect tracking: the measured pose becomes the commanded target."""
    pose, log = start.copy(), []
    for _ in range(steps):
        action, step = agent.act(make_obs(pose))
        log.append((step.mode, step.decision, None if action is None else action["gripper"]))
        if action is None:
            break
        if track:
            pose = action["ee_target_world"]
    return log


def test_keypose_dense_keypose_terminate_sequence() -> None:
    start = np.concatenate([[0.1, 0.0, 0.5], DOWN])
    keypose = ScriptedKeypose([
        SimpleNamespace(position=[0.6, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode=1),  # then dense
        SimpleNamespace(position=[0.4, 0.0, 0.4], quaternion=DOWN, gripper=1.0, next_mode="terminate"),
    ])
    down_chunk = np.zeros((16, 7))
    down_chunk[:, 2] = -0.01
    down_chunk[:, 6] = 1.0
    modes_dense = np.ones(16, int)
    modes_last = np.ones(16, int)
    modes_last[0] = 0  # after the first action: back to keypose
    modes_last[3] = 2  # a forecast further ahead in the chunk does not end dense mode
    dense = ScriptedDense([
        SimpleNamespace(actions=down_chunk, modes=modes_dense),
        SimpleNamespace(actions=down_chunk, modes=modes_last),
    ])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=8), salient_point_fn=lambda obs: np.ones(3))
    log = run(agent, start, 100)
    modes = [m for m, _, _ in log]
    # keypose 1: 0.58 m at <= 10 cm per step -> 6 steps; dense: 8 + 1 steps (z drops to 0.11);
    # keypose 2: 0.35 m -> 4 steps; terminate
    assert modes == ["keypose"] * 6 + ["dense"] * 9 + ["keypose"] * 4 + ["terminate"]
    decisions = [(m, d) for m, d, _ in log if d]
    assert decisions == [("keypose", True), ("dense", True), ("dense", True), ("keypose", True)]
    assert dense.calls == 2 and len(keypose.calls) == 2
    assert all(np.allclose(c, 1.0) for c in keypose.calls)  # the salient point reached the policy
    assert agent.done and agent.act(make_obs(start))[0] is None


def test_dense_deltas_compose_on_commanded_target() -> None:
    start = np.concatenate([[0.5, 0.0, 0.3], yaw_to_quat(0.0)])
    keypose = ScriptedKeypose([SimpleNamespace(position=[0.5, 0.0, 0.3], quaternion=yaw_to_quat(0.0), gripper=0.0, next_mode="dense")])
    chunk = np.zeros((16, 7))
    chunk[:, 0] = 0.01
    chunk[:, 5] = 0.1  # 0.1 rad yaw per step
    ending = np.ones(16, int)
    ending[0] = 2  # terminate after the first action of the second chunk
    chunks = [SimpleNamespace(actions=chunk, modes=np.ones(16, int)), SimpleNamespace(actions=chunk, modes=ending)]
    agent = HybridAgent(keypose, ScriptedDense(chunks))
    targets = []
    for _ in range(20):
        action, _ = agent.act(make_obs(start))  # the arm never moves: deltas still accumulate on the command
        if action is None:
            break
        targets.append(action["ee_target_world"])
    # the keypose is already reached at the first step: one step toward it, then 8 + 1 dense actions
    dense_targets = targets[1:]
    assert len(dense_targets) == 9
    expected = start.copy()
    for target in dense_targets:
        expected = apply_delta(expected, chunk[0])
        assert np.allclose(target, expected)
    assert np.isclose(dense_targets[-1][0], 0.59)
    assert agent.done


def test_chunk_plan() -> None:
    assert chunk_plan(["dense"] * 16, 8) == (8, "dense")
    assert chunk_plan(["dense"] * 3 + ["terminate"] * 13, 8) == (8, "dense")  # a forecast only
    assert chunk_plan(["terminate"] + ["dense"] * 15, 8) == (1, "terminate")
    assert chunk_plan(["keypose"] * 16, 8) == (1, "keypose")
    assert chunk_plan(["dense"] * 4, 8) == (4, "dense")
    with pytest.raises(ValueError):
        chunk_plan([], 8)


def test_keypose_budget_and_bad_modes() -> None:
    start = np.concatenate([[0.0, 0.0, 0.5], DOWN])
    keypose = ScriptedKeypose([SimpleNamespace(position=[5.0, 0.0, 0.5], quaternion=DOWN, gripper=0.0, next_mode=2)])
    agent = HybridAgent(keypose, None, AgentConfig(max_keypose_steps=5))
    log = run(agent, start, 20, track=False)  # never reaches: the budget ends the keypose
    assert [m for m, _, _ in log] == ["keypose"] * 5 + ["terminate"]
    bad = HybridAgent(ScriptedKeypose([SimpleNamespace(position=[0, 0, 0], quaternion=DOWN, gripper=0, next_mode=7)]), None)
    with pytest.raises(ValueError, match="mode index 7"):
        bad.act(make_obs(start))


def test_dense_only_agent_ignores_keypose_predictions() -> None:
    """DP (WBC): the dense policy alone keeps going through a 'keypose' mode and stops on terminate."""
    start = np.concatenate([[0.5, 0.0, 0.3], DOWN])
    chunk = np.zeros((16, 7))
    chunk[:, 2] = 0.01
    modes_a = np.zeros(16, int)  # "keypose" after every action: no keypose policy to hand to
    modes_b = np.ones(16, int)
    modes_b[0] = 2
    dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=modes_a), SimpleNamespace(actions=chunk, modes=modes_b)])
    agent = HybridAgent(None, dense, AgentConfig(start_mode="dense"))
    log = run(agent, start, 30)
    assert [m for m, _, _ in log] == ["dense"] * 9 + ["terminate"]
    assert dense.calls == 2
    with pytest.raises(ValueError, match="start in dense mode"):
        HybridAgent(None, dense)


@pytest.mark.parametrize("threshold, expected", [(0.5, [0.0, 1.0, 1.0, 0.0, 1.0]), (None, [0.3, 0.7, 1.0, 0.0, 0.93])])
def test_gripper_commands_are_thresholded_unless_asked_otherwise(threshold, expected) -> None:
    start = np.concatenate([[0.5, 0.0, 0.3], DOWN])
    chunk = np.zeros((16, 7))
    chunk[:4, 6] = [0.3, 0.7, 1.4, -0.2]  # denoised values stray from {0, 1}
    keypose = ScriptedKeypose([SimpleNamespace(position=[0.5, 0.0, 0.3], quaternion=DOWN, gripper=0.93, next_mode=2)])
    dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=np.ones(16, int))])
    agent = HybridAgent(None, dense, AgentConfig(start_mode="dense", execute_steps=4, gripper_threshold=threshold))
    grippers = [g for _, _, g in run(agent, start, 4)]
    keypose_agent = HybridAgent(keypose, None, AgentConfig(gripper_threshold=threshold))
    keypose_agent._decide_keypose(make_obs(start))  # the keypose's probability of "closed"
    assert grippers + [keypose_agent._goal_gripper] == pytest.approx(expected)


@pytest.mark.parametrize("latch", [True, False])
def test_a_closed_gripper_stays_closed_through_chunks_that_end_closed(latch) -> None:
    """Chunks predicted while the fingers close start again from "open" before ramping to closed;
    latched, the command stays closed through them. A chunk that ends open is a release and runs
    as predicted, latched or not."""
    start = np.concatenate([[0.5, 0.0, 0.3], DOWN])
    chunks = []
    for values in ([0.0, 0.7, 0.9, 0.95], [0.02, 0.6, 0.9, 0.9], [0.1, 0.3, 0.2, 0.6], [0.9, 0.8, 0.2, 0.1],
                   [0.1, 0.2, 0.1, 0.0], [0.0, 0.0, 0.8, 0.9]):
        chunk = np.zeros((16, 7))
        chunk[:4, 6] = values
        chunks.append(SimpleNamespace(actions=chunk, modes=np.ones(16, int)))
    agent = HybridAgent(None, ScriptedDense(chunks), AgentConfig(start_mode="dense", execute_steps=4, gripper_latch=latch))
    grippers = [g for _, _, g in run(agent, start, 24)]
    release = [1, 1, 0, 0]
    if latch:
        assert grippers == [0, 1, 1, 1] + [1] * 4 + [1] * 4 + release + [0] * 4 + [0, 0, 1, 1]
    else:
        assert grippers == [0, 1, 1, 1] + [0, 1, 1, 1] + [0, 0, 0, 1] + release + [0] * 4 + [0, 0, 1, 1]


def test_upcoming_target_is_the_next_target_exactly_inside_a_dense_chunk() -> None:
    """What ``upcoming_target`` announces is bit-for-bit the next ``act``'s target, whatever the
    next observation; outside a chunk (keypose steps, a new decision, the end) it says None."""
    start = np.concatenate([[0.1, 0.0, 0.5], DOWN])
    keypose = ScriptedKeypose([SimpleNamespace(position=[0.3, 0.0, 0.3], quaternion=DOWN, gripper=0.0, next_mode="dense")])
    chunk = np.zeros((16, 7))
    chunk[:, 0], chunk[:, 5] = 0.01, 0.05
    ending = np.ones(16, int)
    ending[0] = 2
    dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=np.ones(16, int)), SimpleNamespace(actions=chunk, modes=ending)])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=4))
    rng = np.random.default_rng(0)
    pose, announced, modes = start.copy(), [], []
    for _ in range(40):
        expected = agent.upcoming_target()
        action, step = agent.act(make_obs(pose))
        if action is None:
            assert expected is None
            break
        modes.append(step.mode)
        if expected is not None:
            np.testing.assert_array_equal(expected, action["ee_target_world"])
            announced.append(step.mode)
        # the arm lags the command by a random amount: the announcement must not depend on it
        pose = action["ee_target_world"] + np.concatenate([rng.normal(0, 0.003, 3), [0, 0, 0, 0]])
    assert modes.count("dense") == 5  # 4, then 1 before terminate
    assert announced == ["dense"] * 3  # the 2nd..4th actions of the first chunk; decisions are not known ahead


def test_upcoming_target_on_a_keypose_s_way_follows_the_measured_pose() -> None:
    """Given the pose the next observation reports, ``upcoming_target`` is bit-for-bit the next
    keypose interpolation step; None where the next step reaches the keypose (a mode switch)."""
    start = np.concatenate([[0.1, 0.0, 0.5], DOWN])
    keypose = ScriptedKeypose([SimpleNamespace(position=[0.5, 0.1, 0.3], quaternion=DOWN, gripper=0.0, next_mode=2)])
    agent = HybridAgent(keypose, None, AgentConfig())
    rng = np.random.default_rng(1)
    pose, announced = start.copy(), 0
    action, _ = agent.act(make_obs(pose))
    assert agent.upcoming_target() is None  # no measured pose: not known yet
    for _ in range(20):
        pose = action["ee_target_world"] + np.concatenate([rng.normal(0, 0.002, 3), [0, 0, 0, 0]])  # tracking error
        expected = agent.upcoming_target(pose)
        action, step = agent.act(make_obs(pose))
        if action is None:
            assert expected is None
            break
        np.testing.assert_array_equal(expected, action["ee_target_world"])
        announced += 1
    assert action is None and announced >= 4


def test_dense_deltas_compose_the_quaternions_a_remote_chunk_sent() -> None:
    """A remote chunk's rotations arrive as quaternions; the agent composes those, not ones
    recomputed from the rotation vectors they decode to (which can differ in the last bit)."""
    start = np.concatenate([[0.5, 0.0, 0.3], DOWN])
    chunk = np.zeros((4, 7))
    chunk[:, 5] = 0.1  # yaw 0.1 rad per step as rotation vectors ...
    sent = np.tile(yaw_to_quat(0.2), (4, 1))  # ... but the quaternions say 0.2 rad: they win
    dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=np.ones(4, int), delta_quaternions=sent)])
    agent = HybridAgent(None, dense, AgentConfig(start_mode="dense", execute_steps=4))
    action, _ = agent.act(make_obs(start))
    np.testing.assert_allclose(action["ee_target_world"], apply_delta(start, chunk[0], sent[0]))
    assert not np.allclose(action["ee_target_world"], apply_delta(start, chunk[0]))
    np.testing.assert_array_equal(agent.upcoming_target(), apply_delta(action["ee_target_world"], chunk[1], sent[1]))


def closing_chunk() -> SimpleNamespace:
    """A dense chunk that closes the gripper at once and then holds still."""
    chunk = np.zeros((16, 7))
    chunk[:, 6] = 1.0
    return SimpleNamespace(actions=chunk, modes=np.ones(16, int))


def run_gripper(agent: HybridAgent, start: np.ndarray, steps: int, closure_when_closed: float) -> list:
    """Perfect tracking; the fingers read ``closure_when_closed`` after a closed command, 0 after an open one."""
    pose, closure, log = start.copy(), 0.0, []
    for _ in range(steps):
        obs = make_obs(pose)
        obs["gripper_opening"] = closure
        action, step = agent.act(obs)
        if action is None:
            break
        log.append((step.mode, action["gripper"], action["ee_target_world"].copy()))
        pose = action["ee_target_world"]
        closure = closure_when_closed if action["gripper"] >= 0.5 else 0.0
    return log


def test_a_grasp_closed_on_nothing_backs_off_opens_and_asks_the_keypose_policy_again() -> None:
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    pre_grasp = SimpleNamespace(position=[0.5, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode="dense")
    keypose = ScriptedKeypose([pre_grasp, pre_grasp])
    dense = ScriptedDense([closing_chunk() for _ in range(10)])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=4, regrasps=1, empty_grasp_steps=2, regrasp_lift_m=0.05))
    log = run_gripper(agent, start, 20, closure_when_closed=1.0)
    modes = [m for m, _, _ in log]
    grippers = [g for _, g, _ in log]
    # keypose reached at once (1 step); dense closes; the fingers read 1.0 after 2 closed steps;
    # then the back-off: up 5 cm open (one interpolation step), and the keypose policy again
    assert modes[:4] == ["keypose", "dense", "dense", "regrasp"]
    assert grippers[1:3] == [1.0, 1.0] and grippers[3] == 0.0
    np.testing.assert_allclose(log[3][2][:3], [0.5, 0.0, 0.25])
    assert len(keypose.calls) == 2 and agent.regrasps == 1
    assert [d["mode"] for d in agent.decisions][:4] == ["keypose", "dense", "regrasp", "keypose"]
    # the second miss is past the limit: the closed gripper stays closed, as the dense policy says
    assert grippers[-1] == 1.0 and agent.regrasps == 1 and modes[-1] == "dense"


@pytest.mark.parametrize("closure, regrasps", [(0.56, 2), (0.94, 2), (1.0, 0)])
def test_a_held_object_or_regrasps_off_never_backs_off(closure, regrasps) -> None:
    """Fingers stopped by an object read below ``empty_grasp_closure``; ``regrasps=0`` is the
    paper's agent, which never backs off."""
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    keypose = ScriptedKeypose([SimpleNamespace(position=[0.5, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode="dense")])
    dense = ScriptedDense([closing_chunk() for _ in range(10)])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=4, regrasps=regrasps))
    log = run_gripper(agent, start, 30, closure_when_closed=closure)
    assert [m for m, _, _ in log] == ["keypose"] + ["dense"] * 29
    assert all(g == 1.0 for _, g, _ in log[1:]) and agent.regrasps == 0 and len(keypose.calls) == 1


def test_the_dense_policy_alone_backs_off_into_dense_mode() -> None:
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    dense = ScriptedDense([closing_chunk() for _ in range(4)])
    agent = HybridAgent(None, dense, AgentConfig(start_mode="dense", execute_steps=4, regrasps=1))
    log = run_gripper(agent, start, 12, closure_when_closed=1.0)
    modes = [m for m, _, _ in log]
    # the chunk cut short by the back-off, then new chunks from the backed-off pose; one regrasp only
    assert modes == ["dense", "dense", "regrasp"] + ["dense"] * 9 and agent.regrasps == 1
    np.testing.assert_allclose(log[2][2][:3], [0.5, 0.0, 0.25])
    assert dense.calls == 4


@pytest.mark.parametrize("field, value", [("regrasps", -1), ("empty_grasp_steps", 0), ("empty_grasp_closure", 0.0),
                                          ("empty_grasp_closure", 1.5), ("regrasp_lift_m", float("nan"))])
def test_agent_config_refuses_bad_regrasp_settings(field, value) -> None:
    with pytest.raises(ValueError, match=field):
        AgentConfig(**{field: value})


def test_a_terminate_with_the_fingers_closed_on_nothing_is_a_miss() -> None:
    """The policies learnt to terminate after a lift; a terminate read with an empty close (one
    step suffices) is backed off from, while a terminate holding something ends the episode."""
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    pre_grasp = SimpleNamespace(position=[0.5, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode="dense")
    stop = closing_chunk()
    stop.modes = np.full(16, 2)  # terminate after the first (closing) action
    # empty: the back-off (up 5 cm), the keypose again (down 5 cm), the closing action, and the end
    for closure, expected in ((1.0, ["keypose", "dense", "regrasp", "keypose", "dense"]), (0.6, ["keypose", "dense"])):
        keypose = ScriptedKeypose([pre_grasp, pre_grasp])
        agent = HybridAgent(keypose, ScriptedDense([stop, stop]), AgentConfig(execute_steps=4, regrasps=1))
        log = run_gripper(agent, start, 10, closure_when_closed=closure)
        assert [m for m, _, _ in log] == expected and agent.done
        assert agent.regrasps == (1 if closure == 1.0 else 0)
