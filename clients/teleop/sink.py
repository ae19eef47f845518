"""Where targets go: the simulator (the robot: ``homer.clients.teleop.robot_sink``). A sink turns
:class:`~homer.clients.teleop.mapping.Targets` into its own commands and observes; the session needs
only ``reset(seed)``, ``observe()`` (the state the next targets are decided from, at the period's
start), ``step(targets)``, ``success`` and the dataset layout below.

Simulator actions (``HomerEnv.step``): whole-body control sends ``{ee_target_world, gripper,
wbc_mode: "whole_body"}`` (the WBC moves base and arm together toward the world pose) except
while a finger drives the base, when it sends the decoupled ``{base_target, ee_target_world,
gripper}``; base + arm control always sends the decoupled form, so in arm mode the base holds its
target and the arm alone (``arm_only``) reaches.
"""

from __future__ import annotations

from typing import Any

from homer.clients.sim.env import HomerEnv
from homer.clients.teleop.config import CONTROLS, Control
from homer.clients.teleop.mapping import Targets
from homer_client.vocabulary import Observation


def simulator_action(targets: Targets, control: Control) -> dict[str, Any]:
    """``HomerEnv.step``'s action for ``targets`` under ``control`` (see the module docstring)."""
    if control == "base_arm" or targets.base_driven:
        return {
            "base_target": targets.base_target_world.copy(),
            "ee_target_world": targets.ee_target_world.copy(),
            "gripper": targets.gripper,
        }
    return {"ee_target_world": targets.ee_target_world.copy(), "gripper": targets.gripper, "wbc_mode": "whole_body"}


class SimulatorSink:
    """Steps a :class:`HomerEnv` at its control rate with the latest targets."""

    def __init__(self, env: HomerEnv, control: Control) -> None:
        if control not in CONTROLS:
            raise ValueError(f"control must be one of {list(CONTROLS)}, got {control!r}")
        self.env, self.control = env, control
        self.success = False
        self._obs: Observation | None = None

    @property
    def task_name(self) -> str:
        return self.env.task.name

    @property
    def prompt(self) -> str:
        return self.env.task.prompt()

    @property
    def dataset_layout(self) -> dict[str, Any]:
        """``DatasetWriter``'s cameras, image_size, control_hz, num_points for this simulator."""
        cfg = self.env.config
        return {
            "cameras": cfg.cameras,
            "image_size": cfg.image_size,
            "control_hz": cfg.control_hz,
            "num_points": cfg.num_points,
        }

    def reset(self, seed: int) -> Observation:
        self.success = False
        self._obs = self.env.reset(seed)
        return self._obs

    def observe(self) -> Observation:
        """The observation after the last step (the simulated robot does not move between steps)."""
        if self._obs is None:
            raise RuntimeError("reset the simulator before observing it")
        return self._obs

    def step(self, targets: Targets) -> None:
        self._obs, success, _done, _info = self.env.step(simulator_action(targets, self.control))
        self.success = self.success or success

    def close(self) -> None:
        self.env.close()
