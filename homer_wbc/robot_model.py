"""The project's own MuJoCo model of TidyBot++, built with ``mujoco.MjSpec`` from a table.

A holonomic base (``joint_x``, ``joint_y`` slide along the *world* x, y; ``joint_th`` turns about
z), a Kinova Gen3 arm (``joint_1`` … ``joint_7``, Kinova's published link offsets and twists, see
``ARM_LINKS``) and a parallel-jaw gripper (two coupled fingers, one actuator); primitive geoms only.
Frames: ``base_link`` x forward, y left, z up, on the floor at the base centre; body ``tool`` is
the flange turned 180° about x (tool +z the approach direction, fingers closing along tool ±x);
``pinch_site``, the end effector of every policy and of the controller, has the tool frame,
``PINCH_OFFSET_M`` along tool +z. Cameras look along their -z, y up (MuJoCo's convention;
``homer.clients.sim`` converts them to the OpenCV convention of the gRPC contracts).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from homer_client.geometry import matrix_to_quat

BASE_JOINTS: tuple[str, ...] = ("joint_x", "joint_y", "joint_th")
ARM_JOINTS: tuple[str, ...] = tuple(f"joint_{i}" for i in range(1, 8))
CONTROLLED_JOINTS: tuple[str, ...] = BASE_JOINTS + ARM_JOINTS
FINGER_JOINTS: tuple[str, str] = ("finger_left", "finger_right")
EE_SITE = "pinch_site"
CAMERAS: tuple[str, ...] = ("base1", "base2", "wrist")
GRIPPER_ACTUATOR = "gripper"

# Arm postures, joints 1..7 (rad). Retract tucks the arm above the base.
ARM_RETRACT_Q = np.array([0.0, -0.34906585, 3.14159265, -2.54818071, 0.0, -0.87266463, 1.57079633])
ARM_HOME_Q = np.array([0.0, 0.26179939, 3.14159265, -2.26892803, 0.0, 0.95993109, 1.57079633])
RETRACT_Q = np.concatenate([np.zeros(3), ARM_RETRACT_Q])
HOME_Q = np.concatenate([np.zeros(3), ARM_HOME_Q])

BASE_VELOCITY_LIMIT = np.array([0.5, 0.5, np.pi / 2])  # m/s, m/s, rad/s
ARM_VELOCITY_LIMIT = np.deg2rad([80.0, 80.0, 80.0, 80.0, 140.0, 140.0, 140.0])  # rad/s

FLANGE_OFFSET_M = 0.061525  # bracelet joint frame to the tool flange, along -z of joint 7
PINCH_OFFSET_M = 0.12  # tool flange to the pinch point, along tool +z
FINGER_STROKE_M = 0.04  # travel of each finger from open to closed
FINGER_OPEN_GAP_M = 0.085  # distance between the pads when open


@dataclass(frozen=True)
class ArmMount:
    """Where the arm's base plate sits: ``base_from_arm_mount = Trans(forward_m, 0, height_m)``, axes
    parallel to the base frame (``height_m`` is above the floor, where the base frame sits)."""

    forward_m: float
    height_m: float


SIM_ARM_MOUNT = ArmMount(forward_m=0.0, height_m=0.335)
"""The simulated robot's, as MuJoCo Menagerie's ``stanford_tidybot`` mounts it: on the base centre."""
TIDYBOT_ARM_MOUNT = ArmMount(forward_m=0.1199, height_m=0.3948)
"""TidyBot++ as built (HoMeR's ``constants.ARM_X_OFFSET`` and ``BASE_HEIGHT``): the model that
``--robot tidybot`` and the stand-in robot use."""
ARM_MOUNTS: dict[str, ArmMount] = {"sim": SIM_ARM_MOUNT, "tidybot": TIDYBOT_ARM_MOUNT}


@dataclass(frozen=True)
class ArmLink:
    """One Gen3 joint: its frame's offset in the parent joint frame and the twist about x.

    ``parent_from_joint = Trans(offset_m) * RotX(twist_rad)``; the joint rotates about its own +z.
    """

    joint: str
    offset_m: tuple[float, float, float]
    twist_rad: float
    limit_rad: float | None  # symmetric position limit; None = continuous joint
    mass_kg: float
    radius_m: float  # capsule radius of the link geometry


# Kinova Gen3 (7-DoF, spherical wrist) joint frames, from the manufacturer's kinematic description.
ARM_LINKS: tuple[ArmLink, ...] = (
    ArmLink("joint_1", (0.0, 0.0, 0.15643), np.pi, None, 1.377, 0.050),
    ArmLink("joint_2", (0.0, 0.005375, -0.12838), np.pi / 2, np.deg2rad(128.9), 1.164, 0.050),
    ArmLink("joint_3", (0.0, -0.21038, -0.006375), -np.pi / 2, None, 1.164, 0.045),
    ArmLink("joint_4", (0.0, 0.006375, -0.21038), np.pi / 2, np.deg2rad(147.8), 0.930, 0.045),
    ArmLink("joint_5", (0.0, -0.20843, -0.006375), -np.pi / 2, None, 0.678, 0.038),
    ArmLink("joint_6", (0.0, 0.00017505, -0.10593), np.pi / 2, np.deg2rad(120.3), 0.678, 0.038),
    ArmLink("joint_7", (0.0, -0.10593, -0.00017505), -np.pi / 2, None, 0.500, 0.038),
)

BASE_HALF_EXTENTS_M = (0.23, 0.23, 0.16)
CAMERA_MOUNTS = {
    # name: (mount xy on the base, camera height, point the camera looks at), base frame, metres
    "base1": ((0.20, 0.21), 0.80, (0.95, -0.10, 0.0)),
    "base2": ((0.20, -0.21), 0.80, (0.95, 0.10, 0.0)),
}
BASE_CAMERA_FOVY_DEG = 65.0
WRIST_CAMERA_FOVY_DEG = 75.0

ARM_COLLISION_GEOMS: tuple[str, ...] = tuple(
    [f"link_{i}" for i in range(2, 8)] + ["gripper_palm", "finger_left_pad", "finger_right_pad"]
)
BASE_COLLISION_GEOMS: tuple[str, ...] = ("base_body", "base1_mount", "base2_mount")


def _quat_rot_x(angle_rad: float) -> np.ndarray:
    return np.array([np.cos(angle_rad / 2), np.sin(angle_rad / 2), 0.0, 0.0])


_WORLD_UP = np.array([0.0, 0.0, 1.0])


def look_at_quat(position: np.ndarray, target: np.ndarray, up: np.ndarray = _WORLD_UP) -> np.ndarray:
    """Orientation (w x y z) of a MuJoCo camera at ``position`` looking at ``target``.

    MuJoCo cameras look along their -z with +y up, so the camera's axes in the parent frame are
    ``z = -forward``, ``x = forward × up`` (right), ``y = z × x``.
    """
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    z_axis = -forward
    y_axis = np.cross(z_axis, right)
    return matrix_to_quat(np.column_stack([right, y_axis, z_axis]))


def _add_base(worldbody: mujoco.MjsBody) -> mujoco.MjsBody:
    base = worldbody.add_body(name="base_link", pos=[0, 0, 0])
    base.add_joint(name="joint_x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], armature=1.0)
    base.add_joint(name="joint_y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], armature=1.0)
    base.add_joint(name="joint_th", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], armature=1.0)
    hx, hy, hz = BASE_HALF_EXTENTS_M
    base_bits = {"contype": 2, "conaffinity": 2}
    base.add_geom(
        name="base_body",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx, hy, hz],
        pos=[0, 0, hz + 0.015],
        rgba=[0.55, 0.57, 0.57, 1],
        mass=50.0,
        **base_bits,
    )
    base.add_geom(
        name="base_bumper",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[hx + 0.03, hy + 0.03, 0.03],
        pos=[0, 0, 0.045],
        rgba=[0.1, 0.1, 0.1, 1],
        mass=5.0,
        **base_bits,
    )
    for name, ((mx, my), height, target) in CAMERA_MOUNTS.items():
        bottom = 2 * hz + 0.015
        base.add_geom(
            name=f"{name}_mount",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.02, 0, 0],
            fromto=[mx, my, bottom, mx, my, height - 0.03],
            rgba=[0.15, 0.15, 0.15, 1],
            mass=0.5,
            **base_bits,
        )
        cam_pos = np.array([mx + 0.025, my, height])
        base.add_camera(name=name, pos=cam_pos, quat=look_at_quat(cam_pos, np.array(target)), fovy=BASE_CAMERA_FOVY_DEG)
    return base


def _add_arm(base: mujoco.MjsBody, arm_mount: ArmMount) -> mujoco.MjsBody:
    """Adds the Gen3 chain at ``arm_mount``; returns the joint-7 (bracelet) body."""
    mount = base.add_body(name="arm_base", pos=[arm_mount.forward_m, 0, arm_mount.height_m])
    mount.add_geom(
        name="link_0",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.045, 0.07, 0],
        pos=[0, 0, 0.07],
        rgba=[0.75, 0.75, 0.75, 1],
        mass=1.7,
        contype=0,
        conaffinity=0,
    )
    # Each link's geometry is a capsule from its joint frame to the next joint (the last one to
    # the flange), i.e. along the next link's offset expressed in this link's frame.
    ends = [link.offset_m for link in ARM_LINKS[1:]] + [(0.0, 0.0, -FLANGE_OFFSET_M)]
    parent = mount
    for index, (link, end) in enumerate(zip(ARM_LINKS, ends), start=1):
        body = parent.add_body(name=f"link_{index}_body", pos=list(link.offset_m), quat=_quat_rot_x(link.twist_rad))
        body.gravcomp = 1.0  # the arm's own controller compensates gravity, as Kinova's does
        joint_kwargs = {"armature": 0.1, "damping": 1.0}
        if link.limit_rad is not None:
            joint_kwargs.update(limited=mujoco.mjtLimited.mjLIMITED_TRUE, range=[-link.limit_rad, link.limit_rad])
        body.add_joint(name=link.joint, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], **joint_kwargs)
        body.add_geom(
            name=f"link_{index}",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[link.radius_m, 0, 0],
            fromto=[0, 0, 0, *end],
            rgba=[0.78, 0.78, 0.8, 1],
            mass=link.mass_kg,
        )
        parent = body
    return parent


def _add_gripper(bracelet: mujoco.MjsBody) -> None:
    tool = bracelet.add_body(name="tool", pos=[0, 0, -FLANGE_OFFSET_M], quat=_quat_rot_x(np.pi))
    tool.gravcomp = 1.0
    tool.add_geom(
        name="gripper_palm",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.05, 0.025, 0.03],
        pos=[0, 0, 0.04],
        rgba=[0.15, 0.15, 0.15, 1],
        mass=0.8,
    )
    tool.add_site(name=EE_SITE, pos=[0, 0, PINCH_OFFSET_M], size=[0.005, 0, 0], rgba=[1, 0.2, 0.2, 0.5], group=4)
    # The wrist camera sits on the flange beside the fingers and looks along the approach axis.
    wrist_pos = np.array([0.0, -0.06, 0.075])
    tool.add_camera(
        name="wrist",
        pos=wrist_pos,
        fovy=WRIST_CAMERA_FOVY_DEG,
        quat=look_at_quat(wrist_pos, np.array([0.0, 0.0, PINCH_OFFSET_M + 0.08]), up=np.array([0.0, -1.0, 0.0])),
    )
    pad_half = (0.006, 0.012, 0.03)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = tool.add_body(name=f"finger_{side}_body", pos=[0, 0, 0])
        finger.gravcomp = 1.0
        finger.add_joint(
            name=f"finger_{side}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[-sign, 0, 0],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            range=[0.0, FINGER_STROKE_M],
            armature=0.01,
            damping=2.0,
        )
        x_center = sign * (FINGER_OPEN_GAP_M / 2 + pad_half[0])
        finger.add_geom(
            name=f"finger_{side}_pad",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(pad_half),
            pos=[x_center, 0, PINCH_OFFSET_M - 0.012],
            rgba=[0.3, 0.3, 0.32, 1],
            mass=0.05,
            friction=[1.5, 0.02, 0.002],
            condim=4,
            solref=[0.004, 1],
            solimp=[0.95, 0.99, 0.001, 0.5, 2],
            priority=1,
        )
        finger.add_geom(
            name=f"finger_{side}_link",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[pad_half[0], 0.012, 0.02],
            pos=[x_center, 0, 0.075],
            rgba=[0.2, 0.2, 0.2, 1],
            mass=0.03,
            contype=0,
            conaffinity=0,
        )


def _add_actuators(spec: mujoco.MjSpec) -> None:
    gains = {  # joint: (kp, kv); kv ~ critical damping of the driven inertia
        "joint_x": (2.0e5, 2.0e4),
        "joint_y": (2.0e5, 2.0e4),
        "joint_th": (2.0e4, 2.5e3),
        "joint_1": (3000, 150),
        "joint_2": (3000, 150),
        "joint_3": (3000, 150),
        "joint_4": (3000, 150),
        "joint_5": (1000, 50),
        "joint_6": (1000, 50),
        "joint_7": (1000, 50),
    }
    for joint, (kp, kv) in gains.items():
        act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=kp, kv=kv)
        if joint in ("joint_1", "joint_2", "joint_3", "joint_4"):
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-105, 105]
        elif joint.startswith("joint_") and joint[-1].isdigit():
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-52, 52]
    # Gripper: one position servo on the tendon (finger_left + finger_right) / 2, ctrl in [0, 1]
    # (0 open, 1 closed), i.e. force = kp * (ctrl * stroke - tendon) - kv * tendon_velocity.
    tendon = spec.add_tendon(name="gripper_split")
    tendon.wrap_joint("finger_left", 0.5)
    tendon.wrap_joint("finger_right", 0.5)
    kp, kv = 2500.0, 40.0
    grip = spec.add_actuator(name=GRIPPER_ACTUATOR, target="gripper_split", trntype=mujoco.mjtTrn.mjTRN_TENDON)
    grip.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    grip.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    grip.gainprm[0] = kp * FINGER_STROKE_M
    grip.biasprm[0:3] = [0.0, -kp, -kv]
    grip.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    grip.ctrlrange = [0.0, 1.0]
    grip.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    grip.forcerange = [-60.0, 60.0]
    # finger_right = finger_left (polynomial coefficients 0 + 1 * q_left).
    coupling = spec.add_equality(
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1="finger_right",
        name2="finger_left",
        objtype=mujoco.mjtObj.mjOBJ_JOINT,
        solref=[0.005, 1],
    )
    coupling.data[0:5] = [0.0, 1.0, 0.0, 0.0, 0.0]


def _add_keyframes(spec: mujoco.MjSpec, nq_extra: int) -> None:
    for name, q in (("retract", RETRACT_Q), ("home", HOME_Q)):
        qpos = np.concatenate([q, np.zeros(len(FINGER_JOINTS) + nq_extra)])
        ctrl = np.concatenate([q, [0.0]])
        spec.add_key(name=name, qpos=qpos, ctrl=ctrl)


def build_robot_spec(floor: bool = True, keyframes: bool = True, arm_mount: ArmMount = SIM_ARM_MOUNT) -> mujoco.MjSpec:
    """The robot as an editable ``MjSpec`` (2 ms timestep, implicitfast integrator), its arm at
    ``arm_mount`` (the simulator's by default, :data:`TIDYBOT_ARM_MOUNT` for the real robot).

    Scenes add their objects to ``spec.worldbody`` before compiling. Keyframes ``retract`` and
    ``home`` assume the robot's joints are the only ones; pass ``keyframes=False`` when the scene
    adds joints of its own (and set ``qpos`` from ``RETRACT_Q`` instead).

    Collision bits: floor and scene objects keep MuJoCo's default ``contype = conaffinity = 1``,
    which the arm and gripper geoms share; base geoms use bit 2 only, so the base slides without
    floor friction, and an object the base must bump into sets bit 2 in its ``conaffinity``.
    Arm-versus-base contact is left to the controller's collision avoidance
    (``ARM_COLLISION_GEOMS`` against ``BASE_COLLISION_GEOMS``).
    """
    spec = mujoco.MjSpec()
    spec.modelname = "homer_tidybot"
    spec.compiler.degree = False
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    if floor:
        spec.worldbody.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[0, 0, 0.05],
            rgba=[0.82, 0.8, 0.76, 1],
        )
        spec.worldbody.add_light(pos=[0.5, 0, 3.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False)
        spec.worldbody.add_light(pos=[-1.0, 1.0, 2.5], dir=[0.4, -0.3, -1], diffuse=[0.3, 0.3, 0.3], castshadow=False)
    base = _add_base(spec.worldbody)
    bracelet = _add_arm(base, arm_mount)
    _add_gripper(bracelet)
    _add_actuators(spec)
    if keyframes:
        _add_keyframes(spec, nq_extra=0)
    return spec


def load_robot_model(arm_mount: ArmMount = SIM_ARM_MOUNT) -> mujoco.MjModel:
    """The compiled robot on a floor, ready for the controller and tests."""
    return build_robot_spec(arm_mount=arm_mount).compile()


def gripper_opening(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """How closed the gripper is, in [0, 1]: 0 fully open, 1 fully closed (mean finger travel / stroke)."""
    left = data.qpos[model.jnt_qposadr[model.joint("finger_left").id]]
    right = data.qpos[model.jnt_qposadr[model.joint("finger_right").id]]
    return float(np.clip(0.5 * (left + right) / FINGER_STROKE_M, 0.0, 1.0))


def controlled_qpos_indices(model: mujoco.MjModel) -> np.ndarray:
    """``qpos`` addresses of ``CONTROLLED_JOINTS`` in ``model`` (works on any model with those names)."""
    return np.array([model.jnt_qposadr[model.joint(name).id] for name in CONTROLLED_JOINTS])


def controlled_actuator_indices(model: mujoco.MjModel) -> np.ndarray:
    """Actuator ids that drive ``CONTROLLED_JOINTS``, in that order."""
    return np.array([model.actuator(name).id for name in CONTROLLED_JOINTS])


__all__ = [
    "ARM_COLLISION_GEOMS",
    "ARM_MOUNTS",
    "ARM_HOME_Q",
    "ARM_JOINTS",
    "ARM_LINKS",
    "ARM_RETRACT_Q",
    "ARM_VELOCITY_LIMIT",
    "BASE_COLLISION_GEOMS",
    "BASE_JOINTS",
    "BASE_VELOCITY_LIMIT",
    "CAMERAS",
    "CONTROLLED_JOINTS",
    "EE_SITE",
    "FINGER_JOINTS",
    "GRIPPER_ACTUATOR",
    "HOME_Q",
    "RETRACT_Q",
    "SIM_ARM_MOUNT",
    "TIDYBOT_ARM_MOUNT",
    "ArmMount",
    "build_robot_spec",
    "controlled_actuator_indices",
    "controlled_qpos_indices",
    "gripper_opening",
    "load_robot_model",
    "look_at_quat",
]
