"""Obstacle-free RRT demonstrations: one task from the benchmark's distribution, planned and converted.

Pipeline of one demonstration (`generate_demonstration`):
1. draw a task (`lerobot_cape.robot.tasks.sample_task`): start and goal TCP poses + joint configs;
2. plan in joint space with OMPL (RRT by default) where the only constraints are joint limits,
   self-collision, the table and the TCP height limits (`PandaKinematics.is_valid`; no obstacles);
   the planner returns a densely interpolated path that it has re-checked state by state;
3. place waypoints every `WAYPOINT_SPACING` m of TCP path (joint configurations interpolated
   along the dense path, then forward kinematics), re-check every waypoint configuration;
4. keep it if it has at most `MAX_FRAMES` waypoints, otherwise draw a new task.
Everything random comes from `np.random.SeedSequence([seed, index])`, so demonstration `index` of
a given `seed` is the same whichever process makes it and in whatever order.

API
---
``Demonstration``: ``index``, ``poses`` (K, 9) TCP waypoints, ``joint_positions`` (K, 7),
``task`` (the `Task` it solves), ``attempts`` (tasks drawn until one succeeded).
``DemonstrationGenerator(planner="RRT", simplify=True)``: holds the model, checker and planner of one process;
``generate(seed, index) -> Demonstration``.
``start_worker(planner, simplify)`` / ``generate_in_worker((seed, index))``: the same for a process pool.
This module imports no LeRobot, so pool workers start without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lerobot_cape.data.conversion import MAX_FRAMES, WAYPOINT_SPACING, waypoint_arc_lengths
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner
from lerobot_cape.robot.tasks import Task, sample_task

MAX_ATTEMPTS = 50


@dataclass(frozen=True)
class Demonstration:
    index: int
    poses: np.ndarray
    joint_positions: np.ndarray
    task: Task
    attempts: int


def joint_waypoints(dense_path: np.ndarray, kinematics: PandaKinematics, spacing: float) -> np.ndarray:
    """Joint configurations at every `spacing` m of TCP path along a densely interpolated path."""
    tcp = np.array([kinematics.tcp_position(q) for q in dense_path])
    arc, targets = waypoint_arc_lengths(tcp, spacing)
    # Joint configurations where the TCP stands still add no arc length; np.interp needs increasing x.
    moving = np.concatenate([[True], np.diff(arc) > 0])
    arc, dense_path = arc[moving], dense_path[moving]
    waypoints = np.stack([np.interp(targets, arc, dense_path[:, j]) for j in range(7)], axis=1)
    waypoints[-1] = dense_path[-1]
    return waypoints


class DemonstrationGenerator:
    def __init__(
        self,
        planner: str = "RRT",
        simplify: bool = True,
        spacing: float = WAYPOINT_SPACING,
        max_frames: int = MAX_FRAMES,
    ):
        self.kinematics = PandaKinematics()
        self.planner = JointSpacePlanner(self.kinematics.is_valid, planner=planner, simplify=simplify)
        self.spacing = spacing
        self.max_frames = max_frames

    def _attempt(self, rng: np.random.Generator) -> tuple[Task, np.ndarray] | None:
        task = sample_task(rng, self.kinematics)
        path = self.planner.plan(task.start_q, task.goal_q, seed=int(rng.integers(2**31 - 1)))
        if path is None:
            return None
        waypoints = joint_waypoints(path, self.kinematics, self.spacing)
        if len(waypoints) > self.max_frames or not all(self.kinematics.is_valid(q) for q in waypoints):
            return None
        return task, waypoints

    def generate(self, seed: int, index: int) -> Demonstration:
        rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
        for attempt in range(1, MAX_ATTEMPTS + 1):
            result = self._attempt(rng)
            if result is not None:
                task, waypoints = result
                poses = np.array([self.kinematics.fk(q) for q in waypoints])
                return Demonstration(index, poses, waypoints, task, attempt)
        raise RuntimeError(f"demonstration {index} (seed {seed}): no valid path in {MAX_ATTEMPTS} tasks")


_worker_generator: DemonstrationGenerator | None = None


def start_worker(planner: str, simplify: bool) -> None:
    global _worker_generator
    _worker_generator = DemonstrationGenerator(planner, simplify)


def generate_in_worker(job: tuple[int, int]) -> Demonstration:
    return _worker_generator.generate(*job)
