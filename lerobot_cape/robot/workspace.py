"""Where the TCP may be: the benchmark's workspace, in the world frame (tabletop surface at z = 0).

API
---
``TABLE_TOP_Z``, ``TASK_X_RANGE``, ``TASK_Y_RANGE`` (the region in front of the robot where starts
and goals are drawn), ``MIN_TCP_HEIGHT``, ``MAX_TCP_HEIGHT`` (allowed TCP heights above the
tabletop, for starts, goals and every point of a demonstration), ``MIN_START_GOAL_DISTANCE``.
``tcp_height_ok(position) -> bool``: the height constraint alone (what planning enforces).
``in_task_region(position) -> bool``: height constraint and inside the x/y task region (what task
sampling enforces for starts and goals).
"""

import numpy as np

TABLE_TOP_Z = 0.0
# In front of the robot, within comfortable reach of a downward-pointing gripper.
TASK_X_RANGE = (0.3, 0.7)
TASK_Y_RANGE = (-0.4, 0.4)
# The TCP stays above a small object's grasp height; the paper's limit is 0.3 m above the tabletop.
MIN_TCP_HEIGHT = 0.05
MAX_TCP_HEIGHT = 0.3
MIN_START_GOAL_DISTANCE = 0.4


def tcp_height_ok(position: np.ndarray) -> bool:
    height = float(position[2]) - TABLE_TOP_Z
    return MIN_TCP_HEIGHT <= height <= MAX_TCP_HEIGHT


def in_task_region(position: np.ndarray) -> bool:
    x, y = float(position[0]), float(position[1])
    return (
        tcp_height_ok(position)
        and TASK_X_RANGE[0] <= x <= TASK_X_RANGE[1]
        and TASK_Y_RANGE[0] <= y <= TASK_Y_RANGE[1]
    )
