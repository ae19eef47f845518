"""The hybrid agent: follows the keypose and dense sub-policies' predicted modes.

One :meth:`HybridAgent.act` per control step: keyposes are reached by interpolation
(``homer_wbc.interpolation``), dense chunks executed a few actions at a time, ``terminate`` ends
the episode; a missed grasp is retried. Every target is an absolute end-effector pose in the world
frame for the whole-body controller. Numpy only: the sub-policies are any objects with the
``predict`` of :class:`KeyposePredictor` / :class:`DensePredictor` (models or remote clients).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from homer_client.geometry import quat_from_rotvec, quat_multiply, quat_normalize, quat_to_matrix, yaw_to_quat
from homer_client.vocabulary import NUM_POLICY_MODES, ObsKey, PolicyMode, proprio_from_obs
from numpy.typing import NDArray

from homer.config_cli import finite_number, option, whole_number
from homer_wbc.interpolation import interpolation_step, keypose_reached


class KeyposePredictor(Protocol):
    def predict(self, point_cloud: NDArray, proprio: NDArray, salient_point: NDArray | None = None) -> Any:
        """Returns an object with ``position`` (3,), ``quaternion`` (4,), ``gripper`` and
        ``next_mode`` (a ``PolicyMode``, its name or its label)."""


class DensePredictor(Protocol):
    def predict(self, images: NDArray, proprio: NDArray) -> Any:
        """Returns an object with ``actions`` (H, 7) and ``modes`` (H,) (``PolicyMode`` labels or
        names), and optionally ``delta_quaternions`` (H, 4): the rotations of the deltas as
        quaternions (see ``apply_delta``)."""


def chunk_plan(modes: Sequence[PolicyMode | str], execute_steps: int) -> tuple[int, PolicyMode]:
    """(actions of a dense chunk to execute, the mode after them) for the chunk's per-action modes.

    If the mode after the first action is not ``dense``, execute that action and switch to it;
    otherwise execute ``execute_steps`` actions and decide again in dense mode. Modes further ahead
    are forecasts tied to the demonstrations' pace: honouring them made roll-outs that lag the
    demonstrations (a slower lift) terminate before the cube was up.
    """
    if not modes:
        raise ValueError("a dense chunk needs at least one action")
    first = PolicyMode.parse(modes[0])
    if first is not PolicyMode.DENSE:
        return 1, first
    return min(execute_steps, len(modes)), PolicyMode.DENSE


def apply_delta(target_world: NDArray, delta: NDArray, delta_quaternion: NDArray | None = None) -> NDArray[np.float64]:
    """Compose a world-frame delta (dp (3,), rotation vector (3,)) onto a pose (7,):
    ``p' = p + dp``, ``R' = exp([dr]) R``.

    ``delta_quaternion`` (4,) w x y z: the same rotation as a quaternion, where the caller has
    it as such (a remote dense chunk travels as quaternions); by default
    ``quat_from_rotvec(delta[3:6])``. Composing the quaternion the server computed, rather than
    one recomputed from the rotation vector it decodes to, keeps a remote roll-out bit-identical
    to the in-process one.
    """
    rotation = quat_from_rotvec(delta[3:6]) if delta_quaternion is None else np.asarray(delta_quaternion, np.float64)
    out = np.empty(7)
    out[:3] = target_world[:3] + delta[:3]
    out[3:] = quat_normalize(quat_multiply(rotation, target_world[3:]))
    return out


def limit_lead(target_world: NDArray, measured_world: NDArray, max_lead_m: float | None) -> NDArray[np.float64]:
    """``target_world`` (7,) with its position pulled to within ``max_lead_m`` of the measured one.

    Anti-windup for delta actions: with ``d = p_target - p_measured`` (world frame, metres) and
    ``|d| > max_lead_m``, the position becomes ``p_measured + d * max_lead_m / |d|``; the
    orientation is kept. ``None`` leaves the target as it is.
    """
    out = np.array(target_world, np.float64)
    if max_lead_m is None:
        return out
    lead = out[:3] - np.asarray(measured_world[:3], np.float64)
    distance_m = float(np.linalg.norm(lead))
    if distance_m > max_lead_m:
        out[:3] = np.asarray(measured_world[:3], np.float64) + lead * (max_lead_m / distance_m)
    return out


def turn_top_down_jaws(quaternion_world: NDArray, angle_rad: float, max_tilt_rad: float) -> NDArray[np.float64] | None:
    """A top-down grasp orientation (w x y z) turned by ``angle_rad`` about the world vertical,
    or None where the tool's approach axis (its z) tilts more than ``max_tilt_rad`` from
    straight down (a handle grasped from the side is not turned).

    ``q' = q_z(angle) * q``: pre-multiplying rotates about the world z axis, so the approach
    axis stays where it points and the jaws' closing axis turns in the horizontal plane.
    """
    q = quat_normalize(quaternion_world)
    approach_world = quat_to_matrix(q)[:, 2]
    if approach_world[2] > -math.cos(max_tilt_rad):
        return None
    return quat_normalize(quat_multiply(yaw_to_quat(angle_rad), q))


def gripper_command(value: float, threshold: float | None) -> float:
    """A predicted gripper value as a command: 1 (closed) above ``threshold``, else 0 (open);
    with no threshold the value itself, clipped to [0, 1]."""
    if threshold is None:
        return float(np.clip(value, 0.0, 1.0))
    return 1.0 if value > threshold else 0.0


def _threshold_or_none(text: str) -> float | None:
    """``--gripper-threshold``: a finite number, or ``none``."""
    if text.lower() == "none":
        return None
    try:
        return finite_number(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a finite number or 'none', got {text!r}") from None


def _lead_m_or_none(text: str) -> float | None:
    """``--max-target-lead-m``: a distance in metres > 0, or ``none``."""
    if text.lower() == "none":
        return None
    try:
        value = finite_number(text)
    except argparse.ArgumentTypeError:
        value = 0.0
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a finite distance in metres > 0 or 'none', got {text!r}")
    return value


@dataclass(frozen=True)
class AgentConfig:
    """hybrid agent (homer_policy.agent; why these defaults: docs/policies.md)

    Every field with a command-line form is an option of ``homer eval`` and of ``homer benchmark
    generalization`` under the same flag. The ``cli=False`` ones are set by code: the policies'
    (cameras, execute steps, start mode) or constants measured once (closures, step budgets).
    """

    execute_steps: int = field(default=8, metadata=option(cli=False))
    """dense actions executed per chunk (the evaluation takes the dense checkpoint's)"""
    max_keypose_steps: int = field(default=40, metadata=option(cli=False))
    """interpolation steps before a keypose is given up as reached"""
    cameras: tuple[str, ...] = field(default=("base1", "base2", "wrist"), metadata=option(cli=False))
    """the dense policy's image order"""
    start_mode: str = field(default="keypose", metadata=option(cli=False))
    """"dense" runs the dense policy alone (the DP (WBC) baseline)"""
    gripper_threshold: float | None = field(default=0.5, metadata=option(parse=_threshold_or_none, metavar="T"))
    """closed above this prediction, open below (none: as is)"""
    # A chunk predicted while the fingers still close starts from "open" again; thresholded step
    # by step, the fingers chattered on the cube. The latch holds them closed (a chunk that ends
    # open is a release and runs as predicted).
    gripper_latch: bool = True
    """a closed gripper stays closed through chunks that end closed"""
    regrasps: int = field(default=4, metadata=option(parse=whole_number(0), metavar="N"))
    """missed grasps retried per episode (0: none)"""
    # Closure is the observation's ``gripper_opening`` (0 open ... 1 closed); holding an object
    # the fingers read at most 0.77 (tests/test_regrasp.py), closed on nothing 1.0.
    empty_grasp_closure: float = field(default=0.95, metadata=option(cli=False))
    """fingers closed at least this far hold nothing"""
    empty_grasp_steps: int = field(default=2, metadata=option(cli=False))
    """steps closed on nothing that make a missed grasp"""
    regrasp_lift_m: float = field(default=0.05, metadata=option(cli=False))
    """a back-off first lifts the end effector this far straight up, m"""
    regrasp_from_start: bool = True
    """a back-off returns to the episode's start pose"""
    regrasp_turn_deg: float = field(default=90.0, metadata=option(parse=finite_number, metavar="DEG"))
    """the 2nd and 4th retries turn top-down jaws by this"""
    regrasp_turn_max_tilt_rad: float = field(default=math.radians(30.0), metadata=option(cli=False))
    """grasps tilted more than this from straight down (door handles) are not turned"""
    max_target_lead_m: float | None = field(default=None, metadata=option(parse=_lead_m_or_none, metavar="M"))
    """dense targets stay within this of the arm, m (anti-windup)"""

    @property
    def regrasp_turn_rad(self) -> float:
        """``regrasp_turn_deg`` in radians, as the agent turns the jaws."""
        return math.radians(self.regrasp_turn_deg)

    def __post_init__(self) -> None:
        if self.regrasps < 0 or self.empty_grasp_steps < 1:
            raise ValueError(
                f"regrasps must be >= 0 and empty_grasp_steps >= 1, got {self.regrasps}, {self.empty_grasp_steps}"
            )
        if not 0.0 < self.empty_grasp_closure <= 1.0:
            raise ValueError(f"empty_grasp_closure is a closure in (0, 1], got {self.empty_grasp_closure}")
        if not (math.isfinite(self.regrasp_turn_deg) and 0.0 <= self.regrasp_turn_max_tilt_rad < math.pi / 2):
            raise ValueError(
                f"regrasp_turn_deg must be finite and regrasp_turn_max_tilt_rad in [0, pi/2), got "
                f"{self.regrasp_turn_deg}, {self.regrasp_turn_max_tilt_rad}"
            )
        if not (math.isfinite(self.regrasp_lift_m) and self.regrasp_lift_m >= 0.0):
            raise ValueError(f"regrasp_lift_m must be a finite distance >= 0, got {self.regrasp_lift_m}")
        if self.max_target_lead_m is not None and not (
            math.isfinite(self.max_target_lead_m) and self.max_target_lead_m > 0.0
        ):
            raise ValueError(f"max_target_lead_m must be a finite distance > 0 or None, got {self.max_target_lead_m}")


@dataclass
class AgentStep:
    """What the agent did this step, for logs and videos."""

    mode: str  # a PolicyMode, or "regrasp" on a back-off's way
    decision: bool  # a policy was queried this step
    action: dict = field(default_factory=dict)


class HybridAgent:
    """Runs HoMeR's hybrid policy on observations from ``homer.clients.sim`` (or the real robot).

    Starts in ``AgentConfig.start_mode``. A keypose decision asks for an absolute target, its
    gripper command and the next mode, and interpolates toward the target until the measured end
    effector is within tolerance or ``max_keypose_steps`` run out. A dense decision asks for a chunk
    of ``horizon`` actions (world-frame delta position and rotation vector, gripper, mode after
    each) and executes them as :func:`chunk_plan` says; the deltas compose on the *commanded*
    target, which starts from the measured pose on entering dense mode (:func:`apply_delta`,
    optionally :func:`limit_lead`). After ``terminate`` the agent holds its last command.
    """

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
        if keypose is None and PolicyMode.parse(self.config.start_mode) is PolicyMode.KEYPOSE:
            raise ValueError(
                "an agent without a keypose policy must start in dense mode (AgentConfig(start_mode='dense'))"
            )
        self.reset()

    def reset(self) -> None:
        self.mode = PolicyMode.parse(self.config.start_mode)
        self.done = False
        self._goal: NDArray | None = None
        self._goal_gripper = 0.0
        self._goal_next_mode = PolicyMode.DENSE
        self._goal_steps = 0
        # (delta (7,), its rotation as a quaternion, the mode after it, the gripper command)
        self._chunk: list[tuple[NDArray, NDArray, PolicyMode, float]] = []
        self._commanded: NDArray | None = None
        self._gripper = 0.0
        self._empty_grasp_steps = 0
        self._backing_off = False  # the keypose-mode goal is a back-off (shown as mode "regrasp")
        self._turn_next_keypose = False  # the keypose after this back-off turns its jaws
        self._back_off_waypoints: list[NDArray] = []  # the back-off's legs after the current goal
        self._start_pose: NDArray | None = None  # the end effector's pose at the episode's first step
        self.regrasps = 0  # missed grasps recovered from this episode
        self.decisions: list[dict] = []

    # -- decisions -----------------------------------------------------------------------------
    def _decide_keypose(self, obs: dict) -> None:
        assert self.keypose is not None
        salient = self.salient_point_fn(obs) if self.salient_point_fn is not None else None
        pred = self.keypose.predict(np.asarray(obs[ObsKey.POINT_CLOUD]), proprio_from_obs(obs), salient)
        self._goal = np.concatenate([np.asarray(pred.position, np.float64), quat_normalize(pred.quaternion)])
        turned_rad = 0.0
        if self._turn_next_keypose:
            self._turn_next_keypose = False
            turned = turn_top_down_jaws(
                self._goal[3:], self.config.regrasp_turn_rad, self.config.regrasp_turn_max_tilt_rad
            )
            if turned is not None:
                self._goal[3:], turned_rad = turned, self.config.regrasp_turn_rad
        self._goal_gripper = self._gripper_command(float(pred.gripper))
        self._goal_next_mode = PolicyMode.parse(pred.next_mode)
        self._goal_steps = 0
        self.decisions.append(
            {
                "mode": PolicyMode.KEYPOSE,
                "target": self._goal.copy(),
                "next_mode": self._goal_next_mode,
                "salient_point": None if salient is None else np.asarray(salient).copy(),
                "turned_rad": turned_rad,
            }
        )

    def _decide_dense(self, obs: dict) -> None:
        if self.dense is None:
            raise RuntimeError("the keypose policy asked for dense mode but the agent has no dense policy")
        images = np.stack([obs[ObsKey.RGB][cam] for cam in self.config.cameras])
        pred = self.dense.predict(images, proprio_from_obs(obs))
        modes = [PolicyMode.parse(m) for m in np.asarray(pred.modes)]
        if self.keypose is None:  # the dense policy alone (DP (WBC)): nothing to hand a keypose to
            modes = [PolicyMode.DENSE if m is PolicyMode.KEYPOSE else m for m in modes]
        count, after = chunk_plan(modes, self.config.execute_steps)
        actions = np.asarray(pred.actions, np.float64)[:count]
        sent = getattr(pred, "delta_quaternions", None)  # a remote chunk's rotations, as the server made them
        rotations = (
            np.asarray(sent, np.float64)[:count] if sent is not None else [quat_from_rotvec(a[3:6]) for a in actions]
        )
        grippers = self._chunk_gripper_commands(actions[:, 6])
        next_modes = [PolicyMode.DENSE] * (count - 1) + [after]
        self._chunk = list(zip(actions, rotations, next_modes, grippers))
        self.decisions.append({"mode": PolicyMode.DENSE, "actions": actions.copy(), "modes": modes})

    def _chunk_gripper_commands(self, values: NDArray) -> list[float]:
        """The gripper command of each executed step of a chunk (see ``AgentConfig.gripper_latch``)."""
        commands = [self._gripper_command(float(v)) for v in values]
        cfg = self.config
        if cfg.gripper_latch and cfg.gripper_threshold is not None and self._gripper == 1.0 and commands[-1] == 1.0:
            return [1.0] * len(commands)
        return commands

    # -- control step --------------------------------------------------------------------------
    def act(self, obs: dict) -> tuple[dict | None, AgentStep]:
        """The next action ``{"ee_target_world", "gripper"}``, or ``None`` once terminated."""
        measured = np.asarray(obs[ObsKey.EE_POSE_WORLD], np.float64)
        if self._start_pose is None:
            self._start_pose = measured.copy()
        if self._missed_grasp(obs):
            self.done = False  # a "terminate" with the fingers closed on nothing is a miss too
            self._back_off(measured)
        for _ in range(NUM_POLICY_MODES + 1):  # a mode switch may need another decision this step
            if self.done:
                return None, AgentStep(mode=PolicyMode.TERMINATE, decision=False)
            if self.mode is PolicyMode.KEYPOSE:
                decision = self._goal is None
                if decision:
                    self._decide_keypose(obs)
                assert self._goal is not None
                if (
                    not decision and keypose_reached(measured, self._goal)
                ) or self._goal_steps >= self.config.max_keypose_steps:
                    if self._back_off_waypoints:  # the back-off's next leg
                        self._goal, self._goal_steps = self._back_off_waypoints.pop(0), 0
                        continue
                    self._switch(self._goal_next_mode, measured)
                    continue
                self._goal_steps += 1
                target = interpolation_step(measured, self._goal)
                self._gripper = self._goal_gripper
                self._commanded = target
                action = {"ee_target_world": target, "gripper": self._gripper}
                return action, AgentStep(
                    mode="regrasp" if self._backing_off else PolicyMode.KEYPOSE, decision=decision, action=action
                )
            if self.mode is PolicyMode.DENSE:
                decision = not self._chunk
                if decision:
                    self._decide_dense(obs)
                delta, rotation, next_mode, gripper = self._chunk.pop(0)
                base = self._commanded if self._commanded is not None else measured
                target = limit_lead(apply_delta(base, delta, rotation), measured, self.config.max_target_lead_m)
                self._commanded = target
                self._gripper = gripper
                action = {"ee_target_world": target, "gripper": self._gripper}
                if next_mode is not PolicyMode.DENSE:
                    self._chunk = []
                    self._switch(next_mode, None)
                return action, AgentStep(mode=PolicyMode.DENSE, decision=decision, action=action)
            self.done = True
        raise RuntimeError("agent mode switching did not settle")  # pragma: no cover

    def take_over_dense(self, obs: dict) -> None:
        """Go on in dense mode from ``obs``, where something else (the task's expert, in
        ``homer eval --handoff expert``) brought the arm: the deltas start from the measured pose,
        and a retry backs off to it."""
        self._switch(PolicyMode.DENSE, np.asarray(obs[ObsKey.EE_POSE_WORLD], np.float64))

    def upcoming_target(self, measured_pose: NDArray | None = None) -> NDArray[np.float64] | None:
        """The end-effector target (7,) the next :meth:`act` will return, where it is already known.

        - Inside a dense chunk: the next delta composed on the commanded target (``apply_delta``,
          the same arithmetic as :meth:`act`). Given ``measured_pose`` it is also held within
          ``max_target_lead_m`` of it (:func:`limit_lead`), as :meth:`act` will; without, it is
          the target whenever that limit does not bind, which is the usual case.
        - On a keypose's way, given ``measured_pose`` -- the end effector's pose the next
          observation will report: the next interpolation step from it, unless that pose reaches
          the keypose or the step budget is spent (then the next call switches mode).

        Otherwise (a new decision needs the next observation, or the episode ended) None. What
        can still change the next target: a missed grasp the next observation shows
        (``AgentConfig.regrasps``: the agent backs off instead), or, announced without
        ``measured_pose``, a lead limit that binds. A solve sent ahead for the announced target
        then goes unused (the remote client keys it on the request and drops it). A remote WBC
        client uses this to send the next ``Solve`` before the step that needs it: inside a chunk
        as soon as the current solve answers, on a keypose's way as soon as the physics has
        stepped, while the cameras render.
        """
        if self.done:
            return None
        if self.mode is PolicyMode.DENSE:
            if not self._chunk or self._commanded is None:
                return None
            target = apply_delta(self._commanded, self._chunk[0][0], self._chunk[0][1])
            if measured_pose is None:
                return target
            return limit_lead(target, np.asarray(measured_pose, np.float64), self.config.max_target_lead_m)
        if self.mode is PolicyMode.KEYPOSE and self._goal is not None and measured_pose is not None:
            measured = np.asarray(measured_pose, np.float64)
            if keypose_reached(measured, self._goal) or self._goal_steps >= self.config.max_keypose_steps:
                return None
            return interpolation_step(measured, self._goal)
        return None

    def _missed_grasp(self, obs: dict) -> bool:
        """Whether the fingers have read closed on nothing for ``empty_grasp_steps`` steps of a
        closed command (one step once the policy has said ``terminate``: the policies learnt to
        stop after a lift, not to check it), with a regrasp left."""
        cfg = self.config
        if (
            self.regrasps >= cfg.regrasps
            or self._gripper < 0.5
            or float(obs[ObsKey.GRIPPER_OPENING]) < cfg.empty_grasp_closure
        ):
            self._empty_grasp_steps = 0
            return False
        self._empty_grasp_steps += 1
        return self._empty_grasp_steps >= (1 if self.done else cfg.empty_grasp_steps)

    def _back_off(self, measured: NDArray) -> None:
        """Open, back ``regrasp_lift_m`` straight up (world z), return to the episode's start pose
        (``regrasp_from_start``), then ask the keypose policy again (the dense one, without one);
        the 2nd and 4th retries turn a top-down grasp's jaws (``turn_top_down_jaws``)."""
        self.regrasps += 1
        self._empty_grasp_steps = 0
        self._chunk = []
        self.mode = PolicyMode.KEYPOSE
        self._goal = measured.copy()
        self._goal[2] += self.config.regrasp_lift_m
        self._goal_gripper = 0.0
        self._goal_next_mode = PolicyMode.KEYPOSE if self.keypose is not None else PolicyMode.DENSE
        self._goal_steps = 0
        self._backing_off = True
        from_start = self.config.regrasp_from_start and self._start_pose is not None
        self._back_off_waypoints = [self._start_pose.copy()] if from_start else []
        self._turn_next_keypose = (
            self.keypose is not None and self.regrasps % 2 == 0 and self.config.regrasp_turn_rad != 0.0
        )
        self.decisions.append({"mode": "regrasp", "target": self._goal.copy(), "next_mode": self._goal_next_mode})

    def _gripper_command(self, value: float) -> float:
        return gripper_command(value, self.config.gripper_threshold)

    def _switch(self, mode: PolicyMode, measured: NDArray | None) -> None:
        self.mode = mode
        self._goal = None
        self._backing_off = False
        self._back_off_waypoints = []
        self._chunk = []
        if mode is PolicyMode.DENSE and measured is not None:
            self._commanded = measured.copy()  # dense deltas start from where the arm really is
        if mode is PolicyMode.TERMINATE:
            self.done = True
