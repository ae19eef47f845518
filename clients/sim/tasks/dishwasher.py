"""``dishwasher``: pull a bottom-hinged dishwasher door down past pi/8 rad.

The door hinges along its bottom edge and opens down toward the robot; a counterbalance spring
(4 N m/rad) plus friction loss (2 N m) holds the 2 kg door wherever it is left.
"""

from __future__ import annotations

import numpy as np
from homer.clients.sim.tasks.doors import DoorGeometry, HingedDoorTask


class DishwasherTask(HingedDoorTask):
    name = "dishwasher"
    prefix = "dishwasher"
    max_steps = 1000
    success_angle_rad = np.pi / 8
    X_OFFSET_RANGE = (0.1, 0.7)
    geometry = DoorGeometry(
        width=0.6,
        depth=0.55,
        height=0.7,
        door_thickness=0.025,
        door_bottom=0.08,
        door_top=0.66,
        hinge="horizontal",
        handle_pos=(0.0, 0.6),
        handle_standoff=0.05,
        handle_length=0.30,
        door_density=250.0,
        joint_range=(0.0, 1.5),
        joint_damping=1.0,
        joint_frictionloss=2.0,
        joint_stiffness=4.0,
    )
