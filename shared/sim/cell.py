"""The work cell every task shares: a 1.0 x 0.5 m table at 0.70 m and a UR5e on a pedestal at its long edge.

World frame: origin on the floor under the table centre, x along the table's long side, y away from the robot,
z up. The robot's base sits at table height on a pedestal just off the near long edge, so the whole table top is
free for the tasks and every point of it within 0.75 m of the base axis is in comfortable top-down reach.
"""

from __future__ import annotations

import math

from shared.messages import BodySpec, Pose

TABLE_SIZE = (1.0, 0.5, 0.04)
TABLE_HEIGHT = 0.70
ROBOT_BASE = (0.0, -0.34, TABLE_HEIGHT)
ROBOT_BASE_YAW = -math.pi / 2
PEDESTAL_SIZE = (0.16, 0.16, TABLE_HEIGHT)
# Tool pointing down (tool z = -world z), jaw closing axis along world x.
TOOL_DOWN = (1.0, 0.0, 0.0, 0.0)  # 180 deg about x
HOME_TCP = (0.0, 0.0, 0.95)
# An elbow-up, wrist-down posture the home IK solution is chosen near.
HOME_REFERENCE = (math.pi / 2, -1.9, 1.9, -1.57, -1.57, 0.0)

FIXTURE_COLOR = (0.72, 0.55, 0.36, 1.0)  # wood
PEDESTAL_COLOR = (0.25, 0.25, 0.28, 1.0)


def fixtures() -> list[BodySpec]:
    """The table and the robot pedestal: static bodies in every scene."""
    top_z = TABLE_HEIGHT - TABLE_SIZE[2] / 2
    return [
        BodySpec(
            name="table",
            shape="box",
            size=list(TABLE_SIZE),
            color=FIXTURE_COLOR,
            pose=Pose(position=(0.0, 0.0, top_z)),
            label="table",
        ),
        BodySpec(
            name="pedestal",
            shape="box",
            size=list(PEDESTAL_SIZE),
            color=PEDESTAL_COLOR,
            pose=Pose(position=(ROBOT_BASE[0], ROBOT_BASE[1], TABLE_HEIGHT / 2)),
            label="robot pedestal",
        ),
    ]
