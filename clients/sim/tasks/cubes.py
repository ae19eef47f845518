"""Pick tasks on the floor: lift the named cube (or box) until its centre is above ``LIFT_HEIGHT_M``.

World frame, metres: the robot starts at the origin facing +x; every object rests on the floor with a
free joint, a yaw uniform in [-pi/2, pi/2), its own colour and a position uniform in its task's x and
y ranges. Bodies are named after what they are (``green_cube``, ``small_red_cube``, ...), each with
one geom ``<body>_geom``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import mujoco
import numpy as np
from homer.clients.sim.tasks.base import Task
from homer.clients.sim.tasks.placement import sample_separated_xy
from homer_client.geometry import yaw_to_quat

LIFT_HEIGHT_M = 0.10
CUBE_MAX_STEPS = 325
CUBE_DENSITY = 5000.0  # kg/m^3
CUBE_HALF_EXTENT_M = 0.02
Y_RANGE = (-0.2, 0.2)

COLOURS: dict[str, tuple[float, float, float, float]] = {
    "green": (0.1, 0.75, 0.15, 1.0),
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
    "magenta": (0.85, 0.1, 0.8, 1.0),
}


@dataclass(frozen=True)
class PlacedObject:
    """One free object as sampled: ``size`` is MuJoCo's geom size (box half-extents; cylinder radius, half-height)."""

    body: str
    shape: Literal["box", "cylinder"]
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    xy: tuple[float, float]
    yaw_rad: float
    density: float = CUBE_DENSITY

    @property
    def geom(self) -> str:
        return f"{self.body}_geom"

    @property
    def half_height_m(self) -> float:
        return self.size[2] if self.shape == "box" else self.size[1]

    @property
    def footprint_radius_m(self) -> float:
        """Radius of the circle around the centre that contains the object's floor footprint."""
        return float(np.hypot(self.size[0], self.size[1])) if self.shape == "box" else self.size[0]

    def add_to(self, spec: mujoco.MjSpec) -> None:
        body = spec.worldbody.add_body(
            name=self.body, pos=[self.xy[0], self.xy[1], self.half_height_m], quat=yaw_to_quat(self.yaw_rad)
        )
        body.add_freejoint(name=f"{self.body}_free")
        geom_type = mujoco.mjtGeom.mjGEOM_BOX if self.shape == "box" else mujoco.mjtGeom.mjGEOM_CYLINDER
        size = list(self.size) + [0.0] * (3 - len(self.size))
        body.add_geom(name=self.geom, type=geom_type, size=size, rgba=list(self.rgba), density=self.density)

    def describe(self) -> dict[str, object]:
        return {
            "body": self.body,
            "shape": self.shape,
            "size": list(self.size),
            "xy": list(self.xy),
            "yaw_rad": self.yaw_rad,
        }


class CubeLiftTask(Task):
    """Base of the cube tasks: place ``PlacedObject``s, succeed when the target body is lifted."""

    max_steps = CUBE_MAX_STEPS
    target_body: str = "green_cube"

    def __init__(self) -> None:
        self.objects: tuple[PlacedObject, ...] = ()

    def _sample_objects(self, rng: np.random.Generator) -> list[PlacedObject]:
        raise NotImplementedError

    def build_scene(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        self.objects = tuple(self._sample_objects(rng))
        for obj in self.objects:
            obj.add_to(spec)

    @property
    def target(self) -> PlacedObject:
        """The sampled target object (after ``build_scene``)."""
        for obj in self.objects:
            if obj.body == self.target_body:
                return obj
        raise RuntimeError(f"task {self.name!r}: build_scene() must run before asking for the target")

    @property
    def obstacles(self) -> tuple[PlacedObject, ...]:
        """Every placed object other than the target."""
        return tuple(obj for obj in self.objects if obj.body != self.target_body)

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return bool(data.body(self.target_body).xpos[2] > LIFT_HEIGHT_M)

    def target_point_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return data.body(self.target_body).xpos.copy()

    def target_axes_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The target cube's own axes."""
        return data.body(self.target_body).xmat.reshape(3, 3).copy()

    def prompt(self) -> str:
        return self.target_body.replace("_", " ")

    def segment_names(self) -> dict[str, str]:
        return {obj.body: obj.body for obj in self.objects}

    def describe(self) -> dict[str, object]:
        return {"target_body": self.target_body, "objects": [obj.describe() for obj in self.objects]}


def _yaw(rng: np.random.Generator) -> float:
    return float(rng.uniform(-np.pi / 2, np.pi / 2))


def _cube(
    body: str, colour: str, half_extents: tuple[float, float, float], xy: np.ndarray, yaw_rad: float
) -> PlacedObject:
    return PlacedObject(
        body, "box", tuple(float(h) for h in half_extents), COLOURS[colour], (float(xy[0]), float(xy[1])), yaw_rad
    )


class CubeTask(CubeLiftTask):
    """``cube``: lift a 4 cm green cube placed in x [0.5, 1.3], y [-0.2, 0.2]."""

    name = "cube"
    X_RANGE = (0.5, 1.3)

    def _sample_objects(self, rng: np.random.Generator) -> list[PlacedObject]:
        xy = rng.uniform([self.X_RANGE[0], Y_RANGE[0]], [self.X_RANGE[1], Y_RANGE[1]])
        return [_cube("green_cube", "green", (CUBE_HALF_EXTENT_M,) * 3, xy, _yaw(rng))]


class CubeSizeTask(CubeLiftTask):
    """``cube_size``: lift a green box of random half-extents in [0.02, 0.01, 0.01] .. [0.04, 0.0275, 0.0275].

    Local x is always the longest horizontal side (the grasp closes across local y)."""

    name = "cube_size"
    X_RANGE = (0.5, 1.0)
    HALF_EXTENTS_LOW = (0.02, 0.01, 0.01)
    HALF_EXTENTS_HIGH = (0.04, 0.0275, 0.0275)

    def _sample_objects(self, rng: np.random.Generator) -> list[PlacedObject]:
        half = rng.uniform(self.HALF_EXTENTS_LOW, self.HALF_EXTENTS_HIGH)
        xy = rng.uniform([self.X_RANGE[0], Y_RANGE[0]], [self.X_RANGE[1], Y_RANGE[1]])
        return [_cube("green_cube", "green", tuple(half), xy, _yaw(rng))]


class CubeDistractorTask(CubeLiftTask):
    """``cube_distractor``: lift the green cube among a blue and a magenta cylinder and a small red cube.

    Every pair of centres is at least ``MIN_DISTANCE_M`` apart (rejection sampling)."""

    name = "cube_distractor"
    TARGET_X_RANGE = (0.5, 1.0)
    DISTRACTOR_X_RANGE = (0.6, 0.9)
    MIN_DISTANCE_M = 0.05
    CYLINDER_SIZE = (0.02, 0.01)  # radius, half-height
    SMALL_CUBE_HALF_EXTENT_M = 0.01

    def _sample_objects(self, rng: np.random.Generator) -> list[PlacedObject]:
        xy = sample_separated_xy(
            rng, [(self.TARGET_X_RANGE, Y_RANGE)] + [(self.DISTRACTOR_X_RANGE, Y_RANGE)] * 3, self.MIN_DISTANCE_M
        )
        yaws = [_yaw(rng) for _ in range(4)]
        return [
            _cube("green_cube", "green", (CUBE_HALF_EXTENT_M,) * 3, xy[0], yaws[0]),
            PlacedObject("blue_cylinder", "cylinder", self.CYLINDER_SIZE, COLOURS["blue"], tuple(xy[1]), yaws[1]),
            PlacedObject("magenta_cylinder", "cylinder", self.CYLINDER_SIZE, COLOURS["magenta"], tuple(xy[2]), yaws[2]),
            _cube("small_red_cube", "red", (self.SMALL_CUBE_HALF_EXTENT_M,) * 3, xy[3], yaws[3]),
        ]


class CubeSpecifiedTask(CubeLiftTask):
    """``cube_specified``: a green and a red cube; lift the one ``target`` names ("green" or "red").

    Success is the named cube lifted, whatever the other one does; "red" is the novel-colour test."""

    name = "cube_specified"
    X_RANGE = (0.5, 0.9)
    MIN_DISTANCE_M = 0.02 + 2 * CUBE_HALF_EXTENT_M  # 2 cm gap + the cube size
    TARGETS = ("green", "red")

    def __init__(self, target: str = "green") -> None:
        super().__init__()
        if target not in self.TARGETS:
            raise ValueError(f"cube_specified target must be one of {self.TARGETS}, got {target!r}")
        self.target_colour = target
        self.target_body = f"{target}_cube"

    def _sample_objects(self, rng: np.random.Generator) -> list[PlacedObject]:
        xy = sample_separated_xy(rng, [(self.X_RANGE, Y_RANGE)] * 2, self.MIN_DISTANCE_M)
        yaws = [_yaw(rng) for _ in range(2)]
        return [
            _cube("green_cube", "green", (CUBE_HALF_EXTENT_M,) * 3, xy[0], yaws[0]),
            _cube("red_cube", "red", (CUBE_HALF_EXTENT_M,) * 3, xy[1], yaws[1]),
        ]
