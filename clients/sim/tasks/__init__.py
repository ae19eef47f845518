"""The six simulated HoMeR tasks and ``make_task``: ``cube``, ``cube_size``, ``cube_distractor``,
``cube_specified``, ``cabinet`` and ``dishwasher`` (what each asks: docs/simulation.md).

``reset(seed)`` draws the whole scene from ``np.random.default_rng(seed)``; demonstrations come from
seed 0 up, the evaluation uses the held-out seeds from ``EVALUATION_SEED_START``.
"""

from __future__ import annotations

from typing import Any

from homer.clients.sim.tasks.base import Task
from homer.clients.sim.tasks.cabinet import CabinetTask
from homer.clients.sim.tasks.cubes import CubeDistractorTask, CubeLiftTask, CubeSizeTask, CubeSpecifiedTask, CubeTask
from homer.clients.sim.tasks.dishwasher import DishwasherTask
from homer.clients.sim.tasks.doors import HingedDoorTask

_TASKS: dict[str, type[Task]] = {
    cls.name: cls
    for cls in (CubeTask, CubeSizeTask, CubeDistractorTask, CubeSpecifiedTask, CabinetTask, DishwasherTask)
}
TASK_NAMES: tuple[str, ...] = tuple(_TASKS)
EVALUATION_SEED_START = 100_000


def make_task(name: str, **options: Any) -> Task:
    """A fresh task by name; ``options`` go to its constructor (only ``cube_specified`` takes ``target``)."""
    try:
        cls = _TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; the tasks are {', '.join(TASK_NAMES)}") from None
    try:
        return cls(**options)
    except TypeError:
        raise ValueError(f"task {name!r} does not take the options {sorted(options)}") from None


__all__ = [
    "CabinetTask",
    "CubeDistractorTask",
    "CubeLiftTask",
    "CubeSizeTask",
    "CubeSpecifiedTask",
    "CubeTask",
    "DishwasherTask",
    "EVALUATION_SEED_START",
    "HingedDoorTask",
    "TASK_NAMES",
    "Task",
    "make_task",
]
