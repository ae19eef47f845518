"""Articulated-door tasks: a static carcass with a hinged door and a bar handle; open the door.

The carcass faces the robot, its front plane at world ``x = NOMINAL_FRONT_X_M + dx`` (1 m: every
handle beyond the Gen3's reach of about 0.9 m, so base and arm move together), centred at ``y = dy``.
Handle frame (the ``<p>_handle`` body): +z along the bar, +x the door's outward normal (toward the
robot when closed), the origin at the bar's centre, the task's ``target_point_world``. The hinge
angle (rad) grows as the door opens; damping and friction loss keep a door where it is left.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from homer.clients.sim.tasks.base import Task

NOMINAL_FRONT_X_M = 1.0
PANEL_THICKNESS_M = 0.02
DOOR_GAP_M = 0.003  # between the carcass front and the closed door's back face
BASE_BUMP_CONAFFINITY = 1 | 2  # scene bit + the robot base's bit
HANDLE_RADIUS_M = 0.012

CARCASS_RGBA = (0.72, 0.6, 0.45, 1.0)
DOOR_RGBA = (0.8, 0.7, 0.55, 1.0)
HANDLE_RGBA = (0.2, 0.2, 0.22, 1.0)


@dataclass(frozen=True)
class DoorGeometry:
    """Dimensions of one carcass + door + handle (metres, radians; carcass axes = world axes).

    ``width`` along y, ``depth`` along x, ``height`` along z from the floor. The door is a
    ``door_thickness`` slab in front of the carcass; ``hinge`` is ``"vertical"`` (at the door's
    -y edge, opening toward the robot about +z) or ``"horizontal"`` (at its bottom edge, opening
    down toward the robot about -y). ``door_bottom`` and ``door_top`` are floor heights.
    ``handle_pos`` is the bar centre in the door plane (y offset from the carcass centre, height
    from the floor); the bar stands ``handle_standoff`` in front of the door, ``handle_length``
    long, along z (vertical hinge) or y (horizontal hinge).
    """

    width: float
    depth: float
    height: float
    door_thickness: float
    door_bottom: float
    door_top: float
    hinge: str
    handle_pos: tuple[float, float]
    handle_standoff: float
    handle_length: float
    door_density: float
    joint_range: tuple[float, float]
    joint_damping: float
    joint_frictionloss: float
    joint_stiffness: float


def _box(
    body: mujoco.MjsBody,
    name: str,
    center: list[float],
    half: list[float],
    rgba: tuple[float, ...],
    density: float = 500.0,
) -> None:
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        pos=center,
        size=half,
        rgba=list(rgba),
        conaffinity=BASE_BUMP_CONAFFINITY,
        density=density,
    )


class HingedDoorTask(Task):
    """Open a hinged door past ``success_angle_rad``; subclasses give the geometry and placement ranges.

    Bodies (``<p>`` the ``prefix``): the static carcass ``<p>``, its child ``<p>_door`` with the joint
    ``<p>_door_hinge``, and ``<p>_handle`` welded to the door. The door's contacts with its carcass
    are filtered; every geom has ``conaffinity`` bit 2, so the robot's base bumps into it.
    """

    prefix: str
    geometry: DoorGeometry
    success_angle_rad: float
    X_OFFSET_RANGE: tuple[float, float]
    Y_OFFSET_RANGE: tuple[float, float] = (-0.5, 0.5)
    # The expert's last stretch to the handle: within this distance, m, it moves at a speed drawn
    # from this range, m/step, instead of its approach speed (None: one speed all the way).
    FINAL_APPROACH: tuple[float, tuple[float, float]] | None = None
    # ``view_keypose``: the expert's first keypose stops this far (m, drawn from the range) behind
    # its pre-grasp pose, along the approach. From the start pose the base cameras' view ends
    # about 0.8 - 0.27 d m above the floor at d m ahead of them, below a handle 1.2 m or more away, so the
    # second keypose is chosen from a cloud that shows the handle.
    VIEW_STANDOFF_M: tuple[float, float] = (0.25, 0.35)

    def __init__(self, view_keypose: bool = False) -> None:
        if not isinstance(view_keypose, bool):
            raise ValueError(f"view_keypose is true or false, got {view_keypose!r}")
        self.view_keypose = view_keypose
        self.offset_xy: tuple[float, float] | None = None

    @property
    def carcass_body(self) -> str:
        return self.prefix

    @property
    def door_body(self) -> str:
        return f"{self.prefix}_door"

    @property
    def handle_body(self) -> str:
        return f"{self.prefix}_handle"

    @property
    def target_body(self) -> str:
        """The body the prompt names: the handle."""
        return self.handle_body

    @property
    def hinge_joint(self) -> str:
        return f"{self.prefix}_door_hinge"

    @property
    def front_x_m(self) -> float:
        """World x of the carcass front plane."""
        self._require_built(self.offset_xy)
        return NOMINAL_FRONT_X_M + self.offset_xy[0]  # type: ignore[index]

    def build_scene(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        dx = float(rng.uniform(*self.X_OFFSET_RANGE))
        dy = float(rng.uniform(*self.Y_OFFSET_RANGE))
        self.offset_xy = (dx, dy)
        g, t = self.geometry, PANEL_THICKNESS_M
        front_x = NOMINAL_FRONT_X_M + dx
        # Carcass frame: origin on the floor at the centre of the front plane, axes = world axes.
        carcass = spec.worldbody.add_body(name=self.carcass_body, pos=[front_x, dy, 0.0])
        hw, hd, hh = g.width / 2, g.depth / 2, g.height / 2
        _box(carcass, f"{self.prefix}_back", [g.depth - t / 2, 0, hh], [t / 2, hw, hh], CARCASS_RGBA)
        _box(carcass, f"{self.prefix}_left", [hd, hw - t / 2, hh], [hd, t / 2, hh], CARCASS_RGBA)
        _box(carcass, f"{self.prefix}_right", [hd, -hw + t / 2, hh], [hd, t / 2, hh], CARCASS_RGBA)
        _box(carcass, f"{self.prefix}_top", [hd, 0, g.height - t / 2], [hd, hw - t, t / 2], CARCASS_RGBA)
        _box(
            carcass, f"{self.prefix}_bottom", [hd, 0, g.door_bottom / 2], [hd, hw - t, g.door_bottom / 2], CARCASS_RGBA
        )

        # Door body frame: on the hinge line, at the door's mid-thickness, axes = world axes when closed.
        door_x = -(DOOR_GAP_M + g.door_thickness / 2)
        door_w = g.width - 0.01
        door_h = g.door_top - g.door_bottom
        if g.hinge == "vertical":
            hinge_pos, axis = [door_x, -door_w / 2, 0.0], [0.0, 0.0, 1.0]
            slab_center = [0.0, door_w / 2, (g.door_bottom + g.door_top) / 2]
            handle_center = [-(g.door_thickness / 2 + g.handle_standoff), g.handle_pos[0] + door_w / 2, g.handle_pos[1]]
            # local x = outward (-x world), local z = bar (+z world)
            handle_quat = [0.0, 0.0, 0.0, 1.0]
        elif g.hinge == "horizontal":
            hinge_pos, axis = [door_x, 0.0, g.door_bottom], [0.0, -1.0, 0.0]
            slab_center = [0.0, 0.0, door_h / 2]
            handle_center = [
                -(g.door_thickness / 2 + g.handle_standoff),
                g.handle_pos[0],
                g.handle_pos[1] - g.door_bottom,
            ]
            # local x = outward (-x world), local z = bar (+y world): columns (-1,0,0), (0,0,1), (0,1,0)
            handle_quat = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]
        else:
            raise ValueError(f"hinge must be 'vertical' or 'horizontal', got {g.hinge!r}")
        door = carcass.add_body(name=self.door_body, pos=hinge_pos)
        door.add_joint(
            name=self.hinge_joint,
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axis,
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            range=list(g.joint_range),
            damping=g.joint_damping,
            frictionloss=g.joint_frictionloss,
            stiffness=g.joint_stiffness,
            springref=0.0,
            armature=0.05,
        )
        _box(
            door,
            f"{self.door_body}_geom",
            slab_center,
            [g.door_thickness / 2, door_w / 2, door_h / 2],
            DOOR_RGBA,
            g.door_density,
        )

        handle = door.add_body(name=self.handle_body, pos=handle_center, quat=handle_quat)
        half_len = g.handle_length / 2
        handle.add_geom(
            name=f"{self.handle_body}_bar",
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[HANDLE_RADIUS_M, half_len, 0],
            rgba=list(HANDLE_RGBA),
            conaffinity=BASE_BUMP_CONAFFINITY,
            density=800.0,
            friction=[1.2, 0.02, 0.002],
        )
        for side, sign in (("a", 1.0), ("b", -1.0)):
            post_z = sign * (half_len - 0.01)
            handle.add_geom(
                name=f"{self.handle_body}_post_{side}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                pos=[-g.handle_standoff / 2, 0, post_z],
                size=[g.handle_standoff / 2, 0.008, 0.008],
                rgba=list(HANDLE_RGBA),
                conaffinity=BASE_BUMP_CONAFFINITY,
                density=800.0,
            )

    def initialize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Door closed and at rest."""
        del rng
        joint = model.joint(self.hinge_joint)
        data.qpos[joint.qposadr[0]] = 0.0
        data.qvel[joint.dofadr[0]] = 0.0
        mujoco.mj_forward(model, data)

    def door_angle_rad(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        """Hinge angle: 0 closed, growing as the door opens."""
        return float(data.qpos[model.joint(self.hinge_joint).qposadr[0]])

    def set_door_angle(self, model: mujoco.MjModel, data: mujoco.MjData, angle_rad: float) -> None:
        """Put the door at ``angle_rad`` (at rest) and recompute kinematics."""
        joint = model.joint(self.hinge_joint)
        data.qpos[joint.qposadr[0]] = angle_rad
        data.qvel[joint.dofadr[0]] = 0.0
        mujoco.mj_forward(model, data)

    def hinge_axis_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(point on the hinge axis (3,), unit axis direction (3,)) in the world, opening = positive rotation."""
        jid = model.joint(self.hinge_joint).id
        return data.xanchor[jid].copy(), data.xaxis[jid].copy()

    def handle_frame_world(
        self, model: mujoco.MjModel, data: mujoco.MjData
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(bar centre (3,), unit bar direction (3,), unit outward door normal (3,)), world."""
        axes = self.target_axes_world(model, data)
        return self.target_point_world(model, data), axes[:, 2].copy(), axes[:, 0].copy()

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return self.door_angle_rad(model, data) > self.success_angle_rad

    def target_point_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.body(self.handle_body).xpos.copy()

    def target_axes_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The handle's frame: x out of the door (toward the robot), z along the bar."""
        return data.body(self.handle_body).xmat.reshape(3, 3).copy()

    def prompt(self) -> str:
        return f"{self.prefix} handle"

    def segment_names(self) -> dict[str, str]:
        return {
            self.carcass_body: self.carcass_body,
            self.door_body: self.door_body,
            self.handle_body: self.handle_body,
        }

    def describe(self) -> dict[str, object]:
        self._require_built(self.offset_xy)
        return {"offset_xy": list(self.offset_xy), "front_x_m": self.front_x_m, "hinge": self.geometry.hinge}  # type: ignore[arg-type]
