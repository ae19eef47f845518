"""``cabinet``: open a side-hinged cabinet door (vertical hinge on the robot's right) past 0.5 rad.

The door opens toward the robot about +z; its vertical bar handle is near the free (left) edge.
"""

from __future__ import annotations

from homer.clients.sim.tasks.doors import DoorGeometry, HingedDoorTask


class CabinetTask(HingedDoorTask):
    name = "cabinet"
    prefix = "cabinet"
    max_steps = 800
    success_angle_rad = 0.5
    X_OFFSET_RANGE = (0.1, 0.8)
    # The fingers hold the vertical bar only when they close within about -2..+1 cm of it along
    # the approach, so the expert slows for the last 4 cm, as a careful teleoperator would.
    FINAL_APPROACH = (0.04, (0.005, 0.008))
    geometry = DoorGeometry(
        width=0.5,
        depth=0.4,
        height=0.8,
        door_thickness=0.02,
        door_bottom=0.06,
        door_top=0.79,
        hinge="vertical",
        handle_pos=(0.25 - 0.005 - 0.06, 0.5),
        handle_standoff=0.06,
        handle_length=0.16,
        door_density=400.0,
        joint_range=(0.0, 2.0),
        joint_damping=0.5,
        joint_frictionloss=0.3,
        joint_stiffness=0.0,
    )
