"""The names that cross module boundaries: policy and control modes, the proprioception layout, the
observation dict, located keypoints and the shared limits (numpy only; the wire enums: ``wire``).

Poses are (7,) ``[x y z qw qx qy qz]`` (metres, unit quaternion) in the frame their name ends with
(``_world``: fixed, z up; ``_base``: the mobile base, x forward, z up); the gripper opening is a
closure, 0 open ... 1 closed.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

# --------------------------------------------------------------------------- modes


class PolicyMode(StrEnum):
    """What the hybrid agent does at a decision: an absolute keypose, a chunk of dense deltas,
    or end the episode; with decoupled control (base + arm) also a base keypose, where the base
    drives to a pose with the arm held still on it (``KEYPOSE`` then moves the arm alone).

    The members' order is the mode's ``label``: the class index of the keypose and dense
    models' mode heads and of a dataset's ``action/mode`` (int8). Trained checkpoints and
    recorded datasets depend on it, so it never changes: whole-body models have the first
    three classes (``WHOLE_BODY_MODES``), decoupled ones all four.
    """

    KEYPOSE = "keypose"
    DENSE = "dense"
    TERMINATE = "terminate"
    BASE_KEYPOSE = "base_keypose"

    @property
    def label(self) -> int:
        """The mode's class index (see the class docstring)."""
        return POLICY_MODES.index(self)

    @classmethod
    def from_label(cls, label: int | np.integer) -> PolicyMode:
        """The mode of a class index (a mode head's argmax, a dataset label)."""
        index = int(label)
        if not 0 <= index < len(POLICY_MODES):
            raise ValueError(f"mode index {index} out of range for {list(POLICY_MODE_NAMES)}")
        return POLICY_MODES[index]

    @classmethod
    def parse(cls, mode: str | int | np.integer) -> PolicyMode:
        """A mode given by name or by label: an in-process prediction gives labels, a remote
        one names."""
        if isinstance(mode, str):
            if mode not in POLICY_MODE_NAMES:
                raise ValueError(f"unknown mode {mode!r}; expected one of {list(POLICY_MODE_NAMES)}")
            return cls(mode)
        return cls.from_label(mode)


POLICY_MODES: Final[tuple[PolicyMode, ...]] = tuple(PolicyMode)
POLICY_MODE_NAMES: Final[tuple[str, ...]] = tuple(mode.value for mode in PolicyMode)
NUM_POLICY_MODES: Final = len(POLICY_MODES)  # the width of a decoupled model's mode heads
WHOLE_BODY_MODES: Final[tuple[PolicyMode, ...]] = POLICY_MODES[:3]  # a whole-body model's classes


def num_policy_modes(control: str) -> int:
    """The width of a model's mode heads for its control (``ControlForm``): 3 or 4 classes."""
    return len(WHOLE_BODY_MODES) if ControlForm.parse(control) is ControlForm.WHOLE_BODY else NUM_POLICY_MODES


def dense_action_dim(control: str) -> int:
    """The width of a dense action row for a control form: 7 whole-body (the end effector's delta
    position and rotation vector, world, and the gripper), 10 base + arm (the base pose's planar
    delta, the end effector's delta in the base frame, the gripper)."""
    return 7 if ControlForm.parse(control) is ControlForm.WHOLE_BODY else 10


class ControlMode(StrEnum):
    """How the whole-body controller moves toward a target: base and arm together, or the arm
    alone (the base joints are not IK variables, so they do not move)."""

    WHOLE_BODY = "whole_body"
    ARM_ONLY = "arm_only"

    @classmethod
    def parse(cls, mode: str, field: str = "mode") -> ControlMode:
        """The mode named ``mode``; a ``ValueError`` naming ``field`` otherwise."""
        if not isinstance(mode, str) or mode not in CONTROL_MODE_NAMES:
            raise ValueError(f"{field} must be one of {list(CONTROL_MODE_NAMES)}, got {mode!r}")
        return cls(mode)


CONTROL_MODE_NAMES: Final[tuple[str, ...]] = tuple(mode.value for mode in ControlMode)


class ControlForm(StrEnum):
    """How a policy's actions move the robot: ``whole_body`` (end-effector targets in the world,
    base and arm solved together) or ``base_arm`` (decoupled: a base target ``(x, y, theta)`` in
    the world and an end-effector target in the base frame, the arm solved with the base still;
    TidyBot++'s base + arm teleoperation). Demonstrations, checkpoints and agents carry one."""

    WHOLE_BODY = "whole_body"
    BASE_ARM = "base_arm"

    @classmethod
    def parse(cls, form: str, field: str = "control") -> ControlForm:
        """The form named ``form``; a ``ValueError`` naming ``field`` otherwise."""
        names = [f.value for f in cls]
        if not isinstance(form, str) or form not in names:
            raise ValueError(f"{field} must be one of {names}, got {form!r}")
        return cls(form)


# --------------------------------------------------------------------------- proprioception

PROPRIO_NAMES: Final[tuple[str, ...]] = ("ee_x", "ee_y", "ee_z", "ee_qw", "ee_qx", "ee_qy", "ee_qz", "gripper_opening")
"""The policies' proprioception vector, float32: the measured end-effector position (world, m),
its orientation (world, w x y z) and the gripper opening (0 open, 1 closed)."""
PROPRIO_DIM: Final = len(PROPRIO_NAMES)
PROPRIO_EE_POSITION_WORLD: Final = slice(0, 3)
PROPRIO_EE_QUATERNION_WORLD: Final = slice(3, 7)
PROPRIO_EE_POSE_WORLD: Final = slice(0, 7)
PROPRIO_GRIPPER_OPENING: Final = 7  # an index: the one scalar


def proprio_vector(ee_pose_world: ArrayLike, gripper_opening: float) -> NDArray[np.float32]:
    """The (PROPRIO_DIM,) float32 proprioception of a (7,) pose and a gripper opening.

    Concatenated in float64 and rounded to float32 once, so every caller (the agent, the policy
    server, the dataset readers) gets the same bits for the same measurement.
    """
    return np.concatenate([np.asarray(ee_pose_world, np.float64), [float(gripper_opening)]]).astype(np.float32)


def proprio_from_obs(obs: Observation | dict[str, Any]) -> NDArray[np.float32]:
    """The proprioception of an observation (``ee_pose_world`` and ``gripper_opening``)."""
    return proprio_vector(obs[ObsKey.EE_POSE_WORLD], obs[ObsKey.GRIPPER_OPENING])


# --------------------------------------------------------------------------- observations


class ObsKey:
    """The keys of an :class:`Observation` (plain strings: an observation is a plain dict)."""

    EE_POSE_WORLD: Final = "ee_pose_world"
    EE_POSE_BASE: Final = "ee_pose_base"
    GRIPPER_OPENING: Final = "gripper_opening"
    BASE_POSE: Final = "base_pose"
    Q: Final = "q"
    STEP: Final = "step"
    RGB: Final = "rgb"
    DEPTH: Final = "depth"
    INTRINSICS: Final = "intrinsics"
    WORLD_FROM_CAMERA: Final = "world_from_camera"
    SEGMENTATION: Final = "segmentation"
    SEGMENT_NAMES: Final = "segment_names"
    POINT_CLOUD: Final = "point_cloud"
    PROMPT: Final = "prompt"


class _ProprioceptiveObservation(TypedDict):
    """The keys every observation of ``HomerEnv`` has (rendering or not)."""

    ee_pose_world: NDArray[np.float64]  # (7,) measured pinch-site pose, world
    ee_pose_base: NDArray[np.float64]  # (7,) the same pose in the base frame
    gripper_opening: float  # 0 open ... 1 closed
    base_pose: NDArray[np.float64]  # (3,) x (m), y (m), theta (rad), world
    q: NDArray[np.float64]  # (10,) measured joints, homer_wbc.robot_model.CONTROLLED_JOINTS order
    step: int  # control steps since reset


class Observation(_ProprioceptiveObservation, total=False):
    """What ``homer.clients.sim.HomerEnv`` observes each control step, and what the agent, the
    policies, the dataset writer and the clients read. Per-camera entries are ``{camera name:
    array}``; the optional keys are present when the environment renders them (``prompt`` where
    a caller adds it)."""

    rgb: dict[str, NDArray[np.uint8]]  # H x W x 3
    depth: dict[str, NDArray[np.float32]]  # H x W, metres along the optical axis
    intrinsics: dict[str, NDArray[np.float64]]  # 3 x 3 pinhole K
    world_from_camera: dict[str, NDArray[np.float64]]  # 4 x 4, OpenCV camera axes
    segmentation: dict[str, NDArray[np.int32]]  # H x W object ids (ground truth, evaluation only)
    segment_names: dict[int, str]  # object id -> body name
    point_cloud: NDArray[np.float32]  # (N, 6): x y z world (m), r g b in [0, 1]
    prompt: str  # the task's prompt, where a caller adds it ("red cube")


# --------------------------------------------------------------------------- keypoints


@dataclass(frozen=True)
class Keypoint:
    """A located point: the camera, the pixel (u column, v row; OpenCV pixel centres) and its
    world point (metres), or ``None`` where the frame had no depth and calibration."""

    camera: str
    u: float
    v: float
    point_world: NDArray[np.float64] | None


@dataclass(frozen=True)
class LocateResult:
    """``points`` best first (empty when the backend pointed at nothing), the backend's answer
    verbatim, the backend that answered and the compute time."""

    points: tuple[Keypoint, ...]
    raw_answer: str
    backend: str = ""
    inference_time_ms: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "points": [
                {
                    "camera": p.camera,
                    "u": p.u,
                    "v": p.v,
                    "point_world": None if p.point_world is None else p.point_world.tolist(),
                }
                for p in self.points
            ],
            "raw_answer": self.raw_answer,
            "backend": self.backend,
            "inference_time_ms": self.inference_time_ms,
        }


# --------------------------------------------------------------------------- shared limits

MAX_NAME_CHARS: Final = 128  # an identifier: a backend, a camera or session name
MAX_PROMPT_CHARS: Final = 2048  # a prompt ("point to the red cube"); MolMo's context is far smaller
