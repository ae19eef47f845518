"""The task protocol: what a simulated HoMeR task adds to the robot's scene and how it is scored.

A ``Task`` is a small object the environment (``homer.clients.sim.env.HomerEnv``) drives each reset:

1. ``build_scene(spec, rng)`` adds the task's named bodies to the robot's ``MjSpec`` (world
   frame: the robot starts at the origin facing +x, z up, metres); every randomised placement
   or size is drawn from ``rng`` here and remembered on the task, so the same seed gives the same
   scene;
2. the environment compiles the spec and puts the robot in ``RETRACT_Q``;
3. ``initialize(model, data, rng)`` sets the task's own state after compilation (doors closed);
4. every control step the environment asks ``success(model, data)``.

``target_point_world`` is the oracle salient point (the point the prompt names), used for
annotation and evaluation; ``segment_names`` maps body names to semantic object names for
segmentation masks.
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
        """(3,) world point the prompt names (target cube centre, handle grasp point), metres."""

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
