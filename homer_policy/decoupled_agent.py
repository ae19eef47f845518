"""The hybrid agent with decoupled control (base + arm): HoMeR (B+A) and the DP (B+A) baseline.

It follows the sub-policies' modes like :class:`homer_policy.agent.HybridAgent`, but commands the
base and the arm apart, as the environment's decoupled action ``{base_target (x, y, theta) world,
ee_target_base (7,) in the base command's frame, gripper}`` takes them:

- ``base_keypose``: the keypose policy's pose ``T_world`` is where the end effector arrives with
  the arm held at its base-frame pose ``H``; the base goal is the planar part of
  ``T_world @ inv(H)`` (x, y and the heading of its x axis), and the arm target stays ``H``.
- ``keypose``: the arm alone moves to ``inv(P(b)) @ T_world`` with the base command ``b`` held.
- ``dense``: a 10-wide row composes a planar delta on ``b`` (in its own frame) and a delta on the
  arm target in the base frame (:func:`homer_policy.agent.apply_delta`), then the gripper.

The B+A agents retry no missed grasps (the paper's have none). Numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from homer_client.geometry import compose_planar, invert_transform, pose_in_planar_frame, pose_vector_to_matrix
from homer_client.vocabulary import NUM_POLICY_MODES, ObsKey, PolicyMode, proprio_from_obs
from numpy.typing import NDArray

from homer_policy.agent import (
    AgentConfig,
    AgentStep,
    DensePredictor,
    KeyposePredictor,
    apply_delta,
    chunk_plan,
    gripper_command,
)
from homer_wbc.interpolation import interpolation_step, keypose_reached, planar_pose_reached

BASE_REACHED_M = 0.02  # a base keypose is reached within this distance ...
BASE_REACHED_RAD = math.radians(3.0)  # ... and this heading
KEYPOSE_MODES = (PolicyMode.KEYPOSE, PolicyMode.BASE_KEYPOSE)


def base_goal_for(ee_goal_world: NDArray, held_ee_base: NDArray) -> NDArray[np.float64]:
    """The base pose (x, y, theta) at which the arm, held at ``held_ee_base``, puts the end
    effector at ``ee_goal_world``: the planar part of ``T_world @ inv(H)``."""
    world_from_base = pose_vector_to_matrix(ee_goal_world) @ invert_transform(pose_vector_to_matrix(held_ee_base))
    return np.array(
        [world_from_base[0, 3], world_from_base[1, 3], math.atan2(world_from_base[1, 0], world_from_base[0, 0])]
    )


class DecoupledAgent:
    """Runs a base + arm policy (checkpoints trained on ``base_arm`` demonstrations)."""

    def __init__(
        self,
        keypose: KeyposePredictor | None,
        dense: DensePredictor | None,
        config: AgentConfig | None = None,
        salient_point_fn: Callable[[dict], NDArray | None] | None = None,
    ) -> None:
        self.keypose = keypose
        self.dense = dense
        self.config = config or AgentConfig()
        self.salient_point_fn = salient_point_fn
        self.reset()

    def reset(self) -> None:
        self.mode = PolicyMode.BASE_KEYPOSE if self.keypose is not None else PolicyMode.DENSE
        self.done = False
        self.regrasps = 0
        self.decisions: list[dict] = []
        self._base_cmd: NDArray | None = None  # (x, y, theta) world
        self._arm_cmd: NDArray | None = None  # (7,) base frame
        self._gripper = 0.0
        self._goal: NDArray | None = None  # a base goal (3,) or an arm goal (7,) in the base frame
        self._goal_gripper = 0.0
        self._goal_next_mode = PolicyMode.DENSE
        self._goal_steps = 0
        self._chunk: list[tuple[NDArray, PolicyMode, float]] = []

    def take_over_dense(self, obs: dict) -> None:
        """Go on in dense mode from ``obs``, where something else (the task's decoupled expert, in
        ``homer eval --handoff expert``) parked the base and moved the arm: the deltas start from
        the measured base pose and arm pose."""
        base_now = np.asarray(obs[ObsKey.BASE_POSE], np.float64)
        self._switch(PolicyMode.DENSE, base_now, np.asarray(obs[ObsKey.EE_POSE_BASE], np.float64))

    def upcoming_target(self, measured_pose: NDArray | None = None) -> None:
        """Nothing is announced ahead (the remote WBC's solve-ahead is whole-body only)."""
        return None

    # -- decisions -----------------------------------------------------------------------------
    def _decide_keypose(self, obs: dict) -> None:
        assert self.keypose is not None and self._base_cmd is not None
        salient = self.salient_point_fn(obs) if self.salient_point_fn is not None else None
        pred = self.keypose.predict(np.asarray(obs[ObsKey.POINT_CLOUD]), proprio_from_obs(obs), salient)
        ee_goal_world = np.concatenate([np.asarray(pred.position, np.float64), np.asarray(pred.quaternion, np.float64)])
        ee_goal_world[3:] /= np.linalg.norm(ee_goal_world[3:])
        if self.mode is PolicyMode.BASE_KEYPOSE:
            self._arm_cmd = np.asarray(obs[ObsKey.EE_POSE_BASE], np.float64).copy()
            self._goal = base_goal_for(ee_goal_world, self._arm_cmd)
        else:
            self._goal = pose_in_planar_frame(self._base_cmd, ee_goal_world)
        self._goal_gripper = self._gripper_command(float(pred.gripper))
        self._goal_next_mode = PolicyMode.parse(pred.next_mode)
        self._goal_steps = 0
        self.decisions.append(
            {
                "mode": self.mode,
                "target": ee_goal_world,
                "goal": self._goal.copy(),
                "next_mode": self._goal_next_mode,
                "salient_point": None if salient is None else np.asarray(salient).copy(),
            }
        )

    def _decide_dense(self, obs: dict) -> None:
        if self.dense is None:
            raise RuntimeError("the keypose policy asked for dense mode but the agent has no dense policy")
        images = np.stack([obs[ObsKey.RGB][cam] for cam in self.config.cameras])
        pred = self.dense.predict(images, proprio_from_obs(obs))
        modes = [PolicyMode.parse(m) for m in np.asarray(pred.modes)]
        if self.keypose is None:  # DP (B+A): nothing to hand a keypose to
            modes = [PolicyMode.DENSE if m in KEYPOSE_MODES else m for m in modes]
        count, after = chunk_plan(modes, self.config.execute_steps)
        actions = np.asarray(pred.actions, np.float64)[:count]
        if actions.shape[1] != 10:
            raise ValueError(f"a base + arm dense policy predicts 10-wide actions, got {actions.shape[1]}")
        grippers = [self._gripper_command(float(v)) for v in actions[:, 9]]
        next_modes = [PolicyMode.DENSE] * (count - 1) + [after]
        self._chunk = list(zip(actions, next_modes, grippers))
        self.decisions.append({"mode": PolicyMode.DENSE, "actions": actions.copy(), "modes": modes})

    # -- control step --------------------------------------------------------------------------
    def act(self, obs: dict) -> tuple[dict | None, AgentStep]:
        """The next decoupled action ``{"base_target", "ee_target_base", "gripper"}``, or ``None``
        once terminated."""
        base_now = np.asarray(obs[ObsKey.BASE_POSE], np.float64)
        arm_now = np.asarray(obs[ObsKey.EE_POSE_BASE], np.float64)
        if self._base_cmd is None:
            self._base_cmd, self._arm_cmd = base_now.copy(), arm_now.copy()
        for _ in range(NUM_POLICY_MODES + 1):  # a mode switch may need another decision this step
            if self.done:
                return None, AgentStep(mode=PolicyMode.TERMINATE, decision=False)
            if self.mode in KEYPOSE_MODES:
                decision = self._goal is None
                if decision:
                    self._decide_keypose(obs)
                assert self._goal is not None
                if (not decision and self._reached(base_now, arm_now)) or self._goal_steps >= self._step_budget():
                    self._switch(self._goal_next_mode, base_now, arm_now)
                    continue
                self._goal_steps += 1
                if self.mode is PolicyMode.BASE_KEYPOSE:
                    self._base_cmd = self._goal.copy()  # the base steps toward it within its limits
                else:
                    self._arm_cmd = interpolation_step(arm_now, self._goal)
                self._gripper = self._goal_gripper
                return self._action(), AgentStep(mode=self.mode, decision=decision, action=self._action())
            if self.mode is PolicyMode.DENSE:
                decision = not self._chunk
                if decision:
                    self._decide_dense(obs)
                row, next_mode, gripper = self._chunk.pop(0)
                assert self._base_cmd is not None and self._arm_cmd is not None
                self._base_cmd = compose_planar(self._base_cmd, row[:3])
                self._arm_cmd = apply_delta(self._arm_cmd, row[3:9])
                self._gripper = gripper
                action = self._action()
                if next_mode is not PolicyMode.DENSE:
                    self._switch(next_mode, None, None)
                return action, AgentStep(mode=PolicyMode.DENSE, decision=decision, action=action)
            self.done = True
        raise RuntimeError("agent mode switching did not settle")  # pragma: no cover

    def _action(self) -> dict:
        assert self._base_cmd is not None and self._arm_cmd is not None
        return {"base_target": self._base_cmd.copy(), "ee_target_base": self._arm_cmd.copy(), "gripper": self._gripper}

    def _reached(self, base_now: NDArray, arm_now: NDArray) -> bool:
        assert self._goal is not None
        if self.mode is PolicyMode.BASE_KEYPOSE:
            return planar_pose_reached(base_now, self._goal, BASE_REACHED_M, BASE_REACHED_RAD)
        return keypose_reached(arm_now, self._goal)

    def _step_budget(self) -> int:
        """A base keypose may cross the room: twice an arm keypose's steps."""
        budget = self.config.max_keypose_steps
        return 2 * budget if self.mode is PolicyMode.BASE_KEYPOSE else budget

    def _gripper_command(self, value: float) -> float:
        return gripper_command(value, self.config.gripper_threshold)

    def _switch(self, mode: PolicyMode, base_now: NDArray | None, arm_now: NDArray | None) -> None:
        """Enter ``mode``; dense deltas start from where the base and the arm really are."""
        self.mode = mode
        self._goal = None
        self._chunk = []
        if mode is PolicyMode.DENSE and base_now is not None and arm_now is not None:
            self._base_cmd, self._arm_cmd = base_now.copy(), arm_now.copy()
        if mode is PolicyMode.TERMINATE:
            self.done = True
