"""The moving scenes' oracle: a space-time plan that knows every obstacle's motion (path-velocity decomposition).

1. Path: OMPL RRTConnect in joint space among the static obstacles, plus each once-moving (`late`)
   obstacle at its final rest position, all grown by PLANNING_MARGIN (the true-geometry planner's
   check); the back-and-forth (`crossing`) obstacles are left to the timing.
2. Timing: the path's TCP waypoints (0.025 m apart, the pace of every other planner) are emitted one
   control period (0.1 s) each, or the current one is held for a period (the arm waits). A breadth-first
   search over (waypoint, control step) finds the earliest arrival whose every cell is clear: the arm,
   anywhere on the path between the waypoint two periods back and the current one (the servos' lag),
   keeps ORACLE_MARGIN from every moving obstacle over the period and one period either side.
3. If no timing exists within HORIZON_STEPS, the next candidate path is tried: other RRT seeds, and a path
   that avoids the crossing obstacles' whole swept volumes.

The clearance of a configuration to an obstacle changes at most as fast as the obstacle moves, so the
distance is evaluated only where it could have fallen below the margin (`MovingClearance`), which keeps
the exact MuJoCo distance queries few. Deterministic for a given seed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_cape.envs.layouts import PLANNING_MARGIN, inflated
from lerobot_cape.envs.mjcf import build_model, obstacles_model
from lerobot_cape.envs.moving_obstacles import MovingObstacle
from lerobot_cape.envs.scenes import Layout
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import obstacle_geom_ids, robot_geom_ids

CONTROL_PERIOD = 0.1  # s, the env's
WAYPOINT_SPACING = 0.025  # m of TCP travel per control period, as the other planners
ORACLE_MARGIN = 0.03  # m, robot to a moving obstacle: PLANNING_MARGIN plus the arm's tracking error
TIME_RESOLUTION = 0.05  # s between the times a configuration's clearance is bounded at
HORIZON_STEPS = 170  # control steps the schedule may take to arrive (episodes have 200)
SETTLE_STEPS = 10  # control steps held at the goal, clear, after arriving
CANDIDATE_SEEDS = 4  # RRT paths tried, besides the one around the swept volumes
PATH_SUBSAMPLE = 4  # every k-th configuration of the dense joint path (0.005 rad apart) is checked


class MovingClearance:
    """Which times the robot in a configuration comes within `margin` of a moving obstacle."""

    def __init__(self, moving: tuple[MovingObstacle, ...], margin: float = ORACLE_MARGIN):
        self.moving, self.margin = tuple(moving), float(margin)
        model = obstacles_model(tuple(m.at(0.0) for m in self.moving))
        self.kinematics = PandaKinematics(model)
        self.model, self.data = model, self.kinematics.data
        self._robot = robot_geom_ids(model)
        self._movers = sorted(obstacle_geom_ids(model), key=lambda g: int(model.geom(g).name.split("_")[-1]))

    def _distance(self, geom: int, position: np.ndarray, bound: np.ndarray) -> float:
        """Exact distance of the obstacle geom at `position` to the robot; `bound`: bounding-sphere gaps."""
        self.data.geom_xpos[geom] = position
        best = 1.0
        for index in np.argsort(bound):
            if bound[index] >= best:
                break
            best = min(best, mujoco.mj_geomDistance(self.model, self.data, int(self._robot[index]), int(geom),
                                                    best, None))
        return best

    def unsafe(self, q: np.ndarray, times: np.ndarray) -> np.ndarray:
        """(T,) bool: at which of the evenly spaced `times` some moving obstacle is within the margin."""
        unsafe = np.zeros(len(times), dtype=bool)
        if not self.moving:
            return unsafe
        self.kinematics.fk(np.asarray(q))
        centres = self.data.geom_xpos[self._robot].copy()
        radii = self.model.geom_rbound[self._robot]
        step = float(times[1] - times[0]) if len(times) > 1 else 1.0
        # Between two samples an obstacle moves at most speed x step: the margin covers half of that.
        for m, geom, positions in zip(self.moving, self._movers, self._positions(times), strict=True):
            margin = self.margin + m.speed * step / 2
            # Bounding spheres first, for every time at once: only where they come within the margin is
            # the exact distance needed.
            gaps = np.linalg.norm(positions[:, None, :] - centres[None], axis=-1) - radii - self.model.geom_rbound[geom]
            near = np.flatnonzero(gaps.min(axis=1) < margin)
            k = 0
            while k < len(near):
                i = near[k]
                distance = self._distance(geom, positions[i], gaps[i])
                # The distance changes by at most speed x step per sample: it stays on its side of the
                # margin for this many samples.
                steady = max(1, int(abs(distance - margin) / (m.speed * step)))
                if distance < margin:
                    unsafe[i : i + steady] = True
                k = np.searchsorted(near, i + steady)
        return unsafe

    def _positions(self, times: np.ndarray) -> list[np.ndarray]:
        key = (len(times), float(times[0]), float(times[-1]))
        if getattr(self, "_positions_key", None) != key:
            self._positions_key, self._positions_cache = key, [m.position(times) for m in self.moving]
        return self._positions_cache


@dataclass
class SpaceTimePlan:
    """A schedule: `targets[n]` is the TCP target of control step n (then the last one is held)."""

    targets: np.ndarray  # (N, 9)
    arrival_step: int  # the control step whose target is the goal waypoint
    candidate: int  # which candidate path gave it


def _static_layout(layout: Layout, swept: bool) -> Layout:
    """The static obstacles, the once-moving ones at rest where they stop, and with `swept` the crossing
    ones' swept volumes."""
    extra = tuple(m.at(m.period) for m in layout.moving if not m.repeat)
    if swept:
        extra += tuple(m.swept() for m in layout.moving if m.repeat)
    return dataclasses.replace(layout, obstacles=tuple(layout.obstacles) + extra, moving=())


def _tcp_waypoints(kinematics: PandaKinematics, path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    # Imported here: evaluation.classical imports this module.
    from lerobot_cape.evaluation.classical import tcp_waypoints

    return tcp_waypoints(kinematics, path, spacing)


def time_path(path: np.ndarray, kinematics: PandaKinematics, clearance: MovingClearance,
              spacing: float = WAYPOINT_SPACING) -> tuple[np.ndarray, int] | None:
    """(TCP targets per control step, arrival step) along the joint `path`, or None if no timing arrives
    within HORIZON_STEPS with every cell clear (see the module docstring)."""
    poses, indices = _tcp_waypoints(kinematics, path, spacing)
    start_pose = kinematics.fk(path[0])
    at = np.concatenate([[0], indices])  # path index of position p (0: the start, p >= 1: waypoint p - 1)
    positions = len(at)
    n_steps = HORIZON_STEPS + SETTLE_STEPS + 2
    times = np.arange(0.0, (n_steps + 1) * CONTROL_PERIOD + 1e-9, TIME_RESOLUTION)
    cache: dict[int, np.ndarray] = {}

    def unsafe_config(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = clearance.unsafe(path[i], times)
        return cache[i]

    blocked_times = np.zeros((positions, len(times)), dtype=bool)
    for p in range(positions):
        lo, hi = at[max(p - 2, 0)], at[p]
        for i in sorted(set(range(lo, hi + 1, PATH_SUBSAMPLE)) | {hi}):
            blocked_times[p] |= unsafe_config(int(i))
    # Cell (p, n): target p during step n, checked over [(n - 1) T, (n + 2) T].
    per_step = int(round(CONTROL_PERIOD / TIME_RESOLUTION))
    blocked = np.zeros((positions, n_steps), dtype=bool)
    for n in range(n_steps):
        lo, hi = max(0, (n - 1) * per_step), min(len(times), (n + 2) * per_step + 1)
        blocked[:, n] = blocked_times[:, lo:hi].any(axis=1)
    reach = np.zeros((positions, n_steps), dtype=bool)
    previous = np.zeros(positions, dtype=bool)
    previous[0] = True  # before step 0 the arm stands at the start
    goal = positions - 1
    for n in range(HORIZON_STEPS):
        now = previous.copy()
        now[1:] |= previous[:-1]
        now &= ~blocked[:, n]
        reach[:, n] = now
        if now[goal] and not blocked[goal, n : n + SETTLE_STEPS + 1].any():
            schedule = [goal]
            for m in range(n - 1, -1, -1):
                p = schedule[-1]
                schedule.append(p if reach[p, m] else p - 1)
            schedule.reverse()
            targets = np.array([start_pose if p == 0 else poses[p - 1] for p in schedule])
            return targets, n
        previous = now
        if not now.any():
            return None
    return None


def plan_space_time(layout: Layout, q_start, seed: int, max_validity_checks: int = 50_000,
                    margin: float = ORACLE_MARGIN, spacing: float = WAYPOINT_SPACING) -> SpaceTimePlan | None:
    """The oracle's schedule from `q_start` to the layout's goal configuration, or None (no candidate)."""
    from lerobot_cape.robot.planning import JointSpacePlanner  # OMPL only when planning

    clearance = MovingClearance(layout.moving, margin)
    q_start, q_goal = np.asarray(q_start, dtype=np.float64), np.asarray(layout.goal_qpos, dtype=np.float64)
    candidates = [(False, seed)]
    if any(m.repeat for m in layout.moving):
        candidates.append((True, seed))
    candidates += [(False, seed + k) for k in range(1, CANDIDATE_SEEDS)]
    checkers: dict[bool, PandaKinematics] = {}
    for index, (swept, candidate_seed) in enumerate(candidates):
        if swept not in checkers:
            checkers[swept] = PandaKinematics(build_model(inflated(_static_layout(layout, swept), PLANNING_MARGIN)))
        checker = checkers[swept]
        planner = JointSpacePlanner(checker.is_valid, planner="RRTConnect", max_validity_checks=max_validity_checks)
        path = planner.plan(q_start, q_goal, seed=candidate_seed)
        if path is None:
            continue
        timed = time_path(path, checker, clearance, spacing)
        if timed is not None:
            return SpaceTimePlan(timed[0], timed[1], index)
    return None


def oracle_seed(layout: Layout, initial_pose: int) -> int:
    """The oracle's RRT seed for an episode: fixed, so the policy replays the plan the generator checked."""
    return int(layout.seed) * 10 + int(initial_pose)
