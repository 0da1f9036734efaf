"""The benchmark's task distribution: where a reach-and-pick episode starts and where its goal is.

Both the demonstration generator (`lerobot_cape.data`) and the environment's scene generator draw
tasks from here, so training and evaluation share one distribution.

API
---
``Task``: frozen dataclass with ``start_pose``, ``goal_pose`` (9,) TCP poses and ``start_q``,
``goal_q`` (7,) joint configurations that reach them (valid: no self/table collision, joint
limits, TCP height limits).
``sample_task(rng, kinematics=None, max_attempts=200) -> Task``: deterministic for the state of the
numpy Generator `rng`. Raises RuntimeError if no valid task was found in `max_attempts` draws.
``sample_tcp_pose(rng, height_range) -> (9,)``: gripper pointing straight down, random yaw.
``seed_configuration(pose) -> (7,)``: an IK seed facing the pose with the wrist turned to its yaw.

Distribution: TCP x/y uniform in the task region (`workspace.TASK_X_RANGE`, `TASK_Y_RANGE`), start
height uniform in [MIN_TCP_HEIGHT, MAX_TCP_HEIGHT], goal height uniform in GOAL_HEIGHT_RANGE (low,
where a target object standing on the table is grasped), yaw uniform in [-pi/2, pi/2] (the
two-finger hand is symmetric under a half turn), start and goal at least
MIN_START_GOAL_DISTANCE apart; draws that IK cannot reach or that collide are redrawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS, JOINT_LOWER, JOINT_UPPER
from lerobot_cape.robot.workspace import (
    MAX_TCP_HEIGHT,
    MIN_START_GOAL_DISTANCE,
    MIN_TCP_HEIGHT,
    TABLE_TOP_Z,
    TASK_X_RANGE,
    TASK_Y_RANGE,
)
from lerobot_cape.rotations import pose_from_position_matrix

START_HEIGHT_RANGE = (MIN_TCP_HEIGHT, MAX_TCP_HEIGHT)
GOAL_HEIGHT_RANGE = (MIN_TCP_HEIGHT, 0.15)
YAW_RANGE = (-np.pi / 2, np.pi / 2)
# TCP frame with yaw 0: x along world x, z (the fingers) pointing down.
_DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Task:
    start_pose: np.ndarray
    goal_pose: np.ndarray
    start_q: np.ndarray
    goal_q: np.ndarray


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def sample_tcp_pose(rng: np.random.Generator, height_range: tuple[float, float]) -> np.ndarray:
    position = np.array([
        rng.uniform(*TASK_X_RANGE),
        rng.uniform(*TASK_Y_RANGE),
        TABLE_TOP_Z + rng.uniform(*height_range),
    ])
    return pose_from_position_matrix(position, _yaw_matrix(rng.uniform(*YAW_RANGE)) @ _DOWN)


def seed_configuration(pose: np.ndarray) -> np.ndarray:
    # From the ready pose, q1 turns the whole arm (and the TCP's yaw) towards the target; turning q7
    # by +delta turns the downward-pointing hand by -delta about the world z axis.
    azimuth = np.arctan2(pose[1], pose[0])
    yaw = np.arctan2(pose[4], pose[3])
    seed = HOME_QPOS.copy()
    seed[0] = azimuth
    seed[6] = HOME_QPOS[6] + np.angle(np.exp(1j * (azimuth - yaw)))
    return np.clip(seed, JOINT_LOWER, JOINT_UPPER)


def _reach(pose: np.ndarray, kinematics: PandaKinematics) -> np.ndarray | None:
    result = solve_ik(pose, seed_configuration(pose))
    return result.q if result.reached and kinematics.is_valid(result.q) else None


_DEFAULT_KINEMATICS: list[PandaKinematics] = []


def sample_task(
    rng: np.random.Generator, kinematics: PandaKinematics | None = None, max_attempts: int = 200
) -> Task:
    if kinematics is None:
        if not _DEFAULT_KINEMATICS:
            _DEFAULT_KINEMATICS.append(PandaKinematics())
        kinematics = _DEFAULT_KINEMATICS[0]
    for _ in range(max_attempts):
        start_pose = sample_tcp_pose(rng, START_HEIGHT_RANGE)
        goal_pose = sample_tcp_pose(rng, GOAL_HEIGHT_RANGE)
        if np.linalg.norm(goal_pose[:3] - start_pose[:3]) < MIN_START_GOAL_DISTANCE:
            continue
        start_q = _reach(start_pose, kinematics)
        if start_q is None:
            continue
        goal_q = _reach(goal_pose, kinematics)
        if goal_q is None:
            continue
        return Task(start_pose, goal_pose, start_q, goal_q)
    raise RuntimeError(f"sample_task: no reachable, collision-free task in {max_attempts} draws")
