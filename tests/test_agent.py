"""The hybrid agent follows a scripted sequence of sub-policy predictions."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from homer_client.geometry import quat_from_axis_angle, quat_multiply, quat_to_matrix, yaw_to_quat

from homer_policy.agent import AgentConfig, HybridAgent, apply_delta, chunk_plan, limit_lead, turn_top_down_jaws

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
    keypose = ScriptedKeypose(
        [
            SimpleNamespace(position=[0.6, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode=1),  # then dense
            SimpleNamespace(position=[0.4, 0.0, 0.4], quaternion=DOWN, gripper=1.0, next_mode="terminate"),
        ]
    )
    down_chunk = np.zeros((16, 7))
    down_chunk[:, 2] = -0.01
    down_chunk[:, 6] = 1.0
    modes_dense = np.ones(16, int)
    modes_last = np.ones(16, int)
    modes_last[0] = 0  # after the first action: back to keypose
    modes_last[3] = 2  # a forecast further ahead in the chunk does not end dense mode
    dense = ScriptedDense(
        [
            SimpleNamespace(actions=down_chunk, modes=modes_dense),
            SimpleNamespace(actions=down_chunk, modes=modes_last),
        ]
    )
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
    keypose = ScriptedKeypose(
        [SimpleNamespace(position=[0.5, 0.0, 0.3], quaternion=yaw_to_quat(0.0), gripper=0.0, next_mode="dense")]
    )
    chunk = np.zeros((16, 7))
    chunk[:, 0] = 0.01
    chunk[:, 5] = 0.1  # 0.1 rad yaw per step
    ending = np.ones(16, int)
    ending[0] = 2  # terminate after the first action of the second chunk
    chunks = [SimpleNamespace(actions=chunk, modes=np.ones(16, int)), SimpleNamespace(actions=chunk, modes=ending)]
    agent = HybridAgent(keypose, ScriptedDense(chunks), AgentConfig(max_target_lead_m=None))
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


def test_limit_lead_pulls_a_far_target_back_along_its_lead_and_keeps_its_orientation() -> None:
    measured = np.concatenate([[0.5, 0.0, 0.02], DOWN])
    near = np.concatenate([[0.52, 0.01, 0.0], yaw_to_quat(0.3)])
    np.testing.assert_array_equal(limit_lead(near, measured, 0.05), near)  # within the limit: unchanged
    far = np.concatenate([[0.56, 0.0, -0.06], yaw_to_quat(0.3)])  # 10 cm ahead: 6 cm in x, 8 cm down
    limited = limit_lead(far, measured, 0.05)
    np.testing.assert_allclose(limited[:3], [0.53, 0.0, -0.02])
    np.testing.assert_array_equal(limited[3:], far[3:])
    np.testing.assert_array_equal(limit_lead(far, measured, None), far)


def test_an_arm_stopped_by_contact_does_not_wind_its_dense_target_up() -> None:
    """The arm is held at z = 2 cm (fingertips on the table) while the chunk goes 1 cm down per
    step for 8 steps, then 1 cm up for 8: the target stays within 5 cm of the arm, and the 8 cm
    lift ends 3 cm above it; without the limit the lift only unwinds 8 cm of wind-up."""
    start = np.concatenate([[0.5, 0.0, 0.02], DOWN])
    chunk = np.zeros((16, 7))
    chunk[:8, 2], chunk[8:, 2] = -0.01, 0.01
    lifted = {}
    for lead in (0.05, None):
        keypose = ScriptedKeypose(
            [SimpleNamespace(position=start[:3], quaternion=DOWN, gripper=0.0, next_mode="dense")]
        )
        dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=np.ones(16, int))])
        agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=16, max_target_lead_m=lead))
        z = [agent.act(make_obs(start))[0]["ee_target_world"][2] for _ in range(17)][1:]  # after the keypose step
        assert min(z) == pytest.approx(0.02 - (0.05 if lead else 0.08))
        lifted[lead] = z[-1] - 0.02
    assert lifted[0.05] == pytest.approx(0.03) and lifted[None] == pytest.approx(0.0, abs=1e-12)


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
    bad = HybridAgent(
        ScriptedKeypose([SimpleNamespace(position=[0, 0, 0], quaternion=DOWN, gripper=0, next_mode=7)]), None
    )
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
    dense = ScriptedDense(
        [SimpleNamespace(actions=chunk, modes=modes_a), SimpleNamespace(actions=chunk, modes=modes_b)]
    )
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
    for values in (
        [0.0, 0.7, 0.9, 0.95],
        [0.02, 0.6, 0.9, 0.9],
        [0.1, 0.3, 0.2, 0.6],
        [0.9, 0.8, 0.2, 0.1],
        [0.1, 0.2, 0.1, 0.0],
        [0.0, 0.0, 0.8, 0.9],
    ):
        chunk = np.zeros((16, 7))
        chunk[:4, 6] = values
        chunks.append(SimpleNamespace(actions=chunk, modes=np.ones(16, int)))
    agent = HybridAgent(
        None, ScriptedDense(chunks), AgentConfig(start_mode="dense", execute_steps=4, gripper_latch=latch)
    )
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
    keypose = ScriptedKeypose(
        [SimpleNamespace(position=[0.3, 0.0, 0.3], quaternion=DOWN, gripper=0.0, next_mode="dense")]
    )
    chunk = np.zeros((16, 7))
    chunk[:, 0], chunk[:, 5] = 0.01, 0.05
    ending = np.ones(16, int)
    ending[0] = 2
    dense = ScriptedDense(
        [SimpleNamespace(actions=chunk, modes=np.ones(16, int)), SimpleNamespace(actions=chunk, modes=ending)]
    )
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


def test_upcoming_target_given_the_measured_pose_is_the_lead_limited_target() -> None:
    """With the arm held still, the chunk's targets run ahead until the lead limit binds; given
    the measured pose, ``upcoming_target`` still announces the next target bit for bit."""
    start = np.concatenate([[0.5, 0.0, 0.3], DOWN])
    keypose = ScriptedKeypose([SimpleNamespace(position=start[:3], quaternion=DOWN, gripper=0.0, next_mode="dense")])
    chunk = np.zeros((16, 7))
    chunk[:, 0] = 0.02
    dense = ScriptedDense([SimpleNamespace(actions=chunk, modes=np.ones(16, int))])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=8, max_target_lead_m=0.05))
    agent.act(make_obs(start))  # the keypose step
    agent.act(make_obs(start))  # the dense decision and its first action
    bound = 0
    for _ in range(7):
        expected = agent.upcoming_target(start)
        action, _ = agent.act(make_obs(start))
        np.testing.assert_array_equal(expected, action["ee_target_world"])
        bound += bool(np.isclose(np.linalg.norm(action["ee_target_world"][:3] - start[:3]), 0.05))
    assert bound >= 5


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
    agent = HybridAgent(
        keypose, dense, AgentConfig(execute_steps=4, regrasps=1, empty_grasp_steps=2, regrasp_lift_m=0.05)
    )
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


def test_turn_top_down_jaws_turns_the_closing_axis_about_the_vertical_and_leaves_side_grasps() -> None:
    down_at_yaw = quat_multiply(yaw_to_quat(0.3), DOWN)
    turned = turn_top_down_jaws(down_at_yaw, np.pi / 2, np.radians(30))
    before, after = quat_to_matrix(down_at_yaw), quat_to_matrix(turned)
    np.testing.assert_allclose(after[:, 2], [0.0, 0.0, -1.0], atol=1e-12)  # still approaching straight down
    turn_world = quat_to_matrix(yaw_to_quat(np.pi / 2))
    np.testing.assert_allclose(after[:, :2], turn_world @ before[:, :2], atol=1e-12)  # the jaws' axes turned 90 deg
    tilted = quat_multiply(quat_from_axis_angle([1.0, 0.0, 0.0], np.radians(20)), DOWN)  # 20 deg from down: turned
    assert turn_top_down_jaws(tilted, np.pi / 2, np.radians(30)) is not None
    side = quat_from_axis_angle([0.0, 1.0, 0.0], np.pi / 2)  # tool z along world x: a handle from the side
    assert turn_top_down_jaws(side, np.pi / 2, np.radians(30)) is None


@pytest.mark.parametrize("from_start", [True, False])
def test_a_back_off_lifts_then_returns_to_the_start_pose_before_the_next_decision(from_start) -> None:
    """From the home pose to a pre-grasp 60 cm away, a miss: up 5 cm, then (``regrasp_from_start``)
    back to the home pose, where the keypose policy is asked again; without it, asked 5 cm up."""
    home = np.concatenate([[0.1, 0.0, 0.5], DOWN])
    pre_grasp = SimpleNamespace(position=[0.6, 0.0, 0.1], quaternion=DOWN, gripper=0.0, next_mode="dense")
    keypose = ScriptedKeypose([pre_grasp, pre_grasp])
    dense = ScriptedDense([closing_chunk() for _ in range(10)])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=4, regrasps=1, regrasp_from_start=from_start))
    poses = []

    class Recording(ScriptedKeypose):
        def predict(self, point_cloud, proprio, salient_point=None):
            poses.append(proprio[:3].copy())  # where the end effector is at each decision
            return super().predict(point_cloud, proprio, salient_point)

    keypose.__class__ = Recording
    log = run_gripper(agent, home, 40, closure_when_closed=1.0)
    backing = [target[:3] for mode, _, target in log if mode == "regrasp"]
    assert agent.regrasps == 1 and len(poses) == 2
    np.testing.assert_allclose(backing[0], [0.6, 0.0, 0.15])  # the lift
    if from_start:
        np.testing.assert_allclose(backing[-1], home[:3])  # the way back ends at the start pose
        np.testing.assert_allclose(poses[1], home[:3])
    else:
        assert len(backing) == 1
        np.testing.assert_allclose(poses[1], [0.6, 0.0, 0.15])


@pytest.mark.parametrize("turn_deg", [90.0, 0.0])
def test_every_second_retry_turns_a_top_down_grasp(turn_deg) -> None:
    """Misses 1..3: the keypose after the 1st back-off repeats the approach, the one after the 2nd
    turns the jaws 90 degrees about the vertical, the 3rd repeats again (``regrasp_turn_deg=0``:
    none turns)."""
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    pre_grasp = SimpleNamespace(position=[0.5, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode="dense")
    keypose = ScriptedKeypose([pre_grasp] * 4)
    dense = ScriptedDense([closing_chunk() for _ in range(10)])
    agent = HybridAgent(keypose, dense, AgentConfig(execute_steps=4, regrasps=3, regrasp_turn_deg=turn_deg))
    run_gripper(agent, start, 40, closure_when_closed=1.0)
    keyposes = [d for d in agent.decisions if d["mode"] == "keypose"]
    assert len(keyposes) == 4 and agent.regrasps == 3
    assert [d["turned_rad"] for d in keyposes] == [0.0, 0.0, np.radians(turn_deg), 0.0]
    expected = turn_top_down_jaws(DOWN, np.pi / 2, np.radians(30)) if turn_deg else DOWN
    np.testing.assert_allclose(keyposes[2]["target"][3:], expected)
    np.testing.assert_allclose(keyposes[3]["target"][3:], DOWN)


@pytest.mark.parametrize("closure, regrasps", [(0.56, 2), (0.94, 2), (1.0, 0)])
def test_a_held_object_or_regrasps_off_never_backs_off(closure, regrasps) -> None:
    """Fingers stopped by an object read below ``empty_grasp_closure``; ``regrasps=0`` is the
    paper's agent, which never backs off."""
    start = np.concatenate([[0.5, 0.0, 0.2], DOWN])
    keypose = ScriptedKeypose(
        [SimpleNamespace(position=[0.5, 0.0, 0.2], quaternion=DOWN, gripper=0.0, next_mode="dense")]
    )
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
    # the chunk cut short by the back-off (up 5 cm, back down to the start pose), then new chunks;
    # one regrasp only
    assert modes == ["dense", "dense", "regrasp", "regrasp"] + ["dense"] * 8 and agent.regrasps == 1
    np.testing.assert_allclose(log[2][2][:3], [0.5, 0.0, 0.25])
    np.testing.assert_allclose(log[3][2][:3], [0.5, 0.0, 0.2])
    assert dense.calls == 3


@pytest.mark.parametrize(
    "field, value",
    [
        ("regrasps", -1),
        ("empty_grasp_steps", 0),
        ("empty_grasp_closure", 0.0),
        ("empty_grasp_closure", 1.5),
        ("regrasp_lift_m", float("nan")),
        ("max_target_lead_m", 0.0),
        ("max_target_lead_m", -0.05),
        ("max_target_lead_m", float("inf")),
        ("regrasp_turn_deg", float("nan")),
        ("regrasp_turn_max_tilt_rad", np.pi / 2),
    ],
)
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
    # empty: the back-off (up 5 cm, then back down to the start pose), the keypose decision's
    # step, the closing action, and the end
    for closure, expected in (
        (1.0, ["keypose", "dense", "regrasp", "regrasp", "keypose", "dense"]),
        (0.6, ["keypose", "dense"]),
    ):
        keypose = ScriptedKeypose([pre_grasp, pre_grasp])
        agent = HybridAgent(keypose, ScriptedDense([stop, stop]), AgentConfig(execute_steps=4, regrasps=1))
        log = run_gripper(agent, start, 10, closure_when_closed=closure)
        assert [m for m, _, _ in log] == expected and agent.done
        assert agent.regrasps == (1 if closure == 1.0 else 0)
