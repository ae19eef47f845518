"""The task protocol: what a simulated task adds to the robot's scene and how it is scored.

At each reset the environment calls ``build_scene(spec, rng)`` (the task's named bodies in the world
frame, every random choice drawn from ``rng`` and remembered), compiles the spec, puts the robot in
``RETRACT_Q`` and calls ``initialize``; every control step it asks ``success``.
"""

from __future__ import annotations

import abc

import mujoco
import numpy as np


class Task(abc.ABC):
    """One simulated task: scene construction, post-compile state, success test."""

    name: str
    max_steps: int  # episode step cap at 10 Hz

    @abc.abstractmethod
    def build_scene(self, spec: mujoco.MjSpec, rng: np.random.Generator) -> None:
        """Add the task's named bodies/geoms to ``spec.worldbody``, randomised from ``rng``."""

    def initialize(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Post-compile state (e.g. doors closed); the default leaves the compiled state as is."""
        del model, data, rng

    @abc.abstractmethod
    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is solved in the current physics state."""

    @abc.abstractmethod
    def target_point_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """The oracle salient point: the (3,) world point (m) the prompt names (cube centre, handle grasp point)."""

    def target_axes_world(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        """(3, 3) world directions (columns) that a grasp's offset from the target point is measured
        along; the world's axes unless the task has a frame of its own (a handle's, a cube's)."""
        del model, data
        return np.eye(3)

    @abc.abstractmethod
    def prompt(self) -> str:
        """The object the task is about, as a short phrase ("green cube", "cabinet handle")."""

    @abc.abstractmethod
    def segment_names(self) -> dict[str, str]:
        """Body name -> semantic object name, for every object body the task adds."""

    def describe(self) -> dict[str, object]:
        """JSON-able record of the sampled scene parameters (for episode attrs and debugging)."""
        return {}

    def _require_built(self, what: object) -> None:
        if what is None:
            raise RuntimeError(f"task {self.name!r}: build_scene() must run before this call")
