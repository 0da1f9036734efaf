"""Joint-space motion planning for the Panda with OMPL (RRT by default, as in the paper).

API
---
``JointSpacePlanner(is_valid, planner="RRT", resolution=0.001, max_step=0.005, simplify=True,
max_validity_checks=200_000, max_time_s=None)``
- ``plan(q_start, q_goal, seed) -> (K, 7) | None``: a collision-free joint path from start to goal,
  densely interpolated (no two consecutive configurations more than `max_step` rad apart in any
  joint) and re-checked state by state with `is_valid`; None when the planner found no path within
  its budget or the dense re-check failed.
``densify(path, max_step) -> (K, 7)``: linear interpolation in joint space.
``path_is_valid(path, is_valid) -> bool``.

Choices
- `planner`: "RRT" (the paper's planner) or "RRTConnect" (bidirectional, much faster where the
  straight line is blocked); both run on the same validity callable.
- `resolution`: OMPL's state-validity checking resolution as a fraction of the joint-space extent;
  0.001 (about 0.013 rad here) because coarser settings let thin collisions slip through.
- `simplify`: OMPL's shortcutting (`reduceVertices`, `ropeShortcutPath`, `collapseCloseVertices`)
  removes RRT's random detours, so demonstrations head to the goal like a human teleoperator would;
  all step-bounded (no time limits) so the result is reproducible.
- Reproducibility: OMPL's RNGs draw their seeds from one global generator; `plan` re-seeds it and
  builds a fresh planner and simplifier per query, and the budget is counted in validity checks
  rather than seconds, so the same seed gives the same path on any machine.
- `max_time_s`: an optional wall-clock limit per query on top of the check budget, for planners
  that must answer in time during an episode (the classical baselines); a query it cuts short
  depends on the machine's speed, one that finishes within it does not. `clock` (default
  `time.perf_counter`) is what it is counted on: the latency-charged evaluation's modelled seconds
  make it deterministic there.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from ompl import base as ob, geometric as og, util as ou

from lerobot_cape.robot.panda_model import JOINT_LOWER, JOINT_UPPER

PLANNERS = {"RRT": og.RRT, "RRTConnect": og.RRTConnect}

# OMPL logs several INFO lines per query; thousands of queries per dataset would bury warnings.
ou.setLogLevel(ou.LOG_WARN)


def _seed_ompl(seed: int) -> None:
    # Re-seeding after the first RNG exists makes OMPL log an error, though the RNGs created
    # afterwards are seeded deterministically, which is all `plan` relies on.
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)  # OMPL rejects seed 0.
    ou.setLogLevel(level)


def densify(path: np.ndarray, max_step: float) -> np.ndarray:
    path = np.asarray(path, dtype=np.float64)
    pieces = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=False):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / max_step)))
        pieces.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(pieces)


def path_is_valid(path: np.ndarray, is_valid: Callable[[np.ndarray], bool]) -> bool:
    return all(is_valid(q) for q in path)


class JointSpacePlanner:
    def __init__(
        self,
        is_valid: Callable[[np.ndarray], bool],
        planner: str = "RRT",
        resolution: float = 0.001,
        max_step: float = 0.005,
        simplify: bool = True,
        max_validity_checks: int = 200_000,
        goal_bias: float = 0.05,
        max_time_s: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ):
        if planner not in PLANNERS:
            raise ValueError(f"planner: expected one of {sorted(PLANNERS)}, got {planner!r}")
        if not 0 < resolution <= 0.001:
            raise ValueError(f"resolution: expected a fraction in (0, 0.001], got {resolution}")
        self.is_valid = is_valid
        self.planner_name = planner
        self.max_step = max_step
        self.simplify = simplify
        self.max_validity_checks = max_validity_checks
        self.goal_bias = goal_bias
        if max_time_s is not None and not max_time_s > 0:
            raise ValueError(f"max_time_s: expected a positive number of seconds or None, got {max_time_s}")
        self.max_time_s = max_time_s
        self.clock = clock  # what `max_time_s` is counted on (the real-time evaluation's modelled seconds)
        self.space = ob.RealVectorStateSpace(7)
        bounds = ob.RealVectorBounds(7)
        for i in range(7):
            bounds.setLow(i, float(JOINT_LOWER[i]))
            bounds.setHigh(i, float(JOINT_UPPER[i]))
        self.space.setBounds(bounds)
        self.space_information = ob.SpaceInformation(self.space)
        self.space_information.setStateValidityChecker(self._check_state)
        self.space_information.setStateValidityCheckingResolution(resolution)
        self.space_information.setup()
        self.validity_checks = 0

    def _check_state(self, state) -> bool:
        self.validity_checks += 1
        return bool(self.is_valid(np.array([state[i] for i in range(7)])))

    def _state(self, q: np.ndarray):
        state = self.space.allocState()
        for i in range(7):
            state[i] = float(q[i])
        return state

    def plan(self, q_start: np.ndarray, q_goal: np.ndarray, seed: int) -> np.ndarray | None:
        q_start, q_goal = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)
        if not (self.is_valid(q_start) and self.is_valid(q_goal)):
            return None
        _seed_ompl(seed)
        problem = ob.ProblemDefinition(self.space_information)
        problem.setStartAndGoalStates(self._state(q_start), self._state(q_goal))
        planner = PLANNERS[self.planner_name](self.space_information)
        if self.planner_name == "RRT":
            planner.setGoalBias(self.goal_bias)
        planner.setProblemDefinition(problem)
        planner.setup()
        self.validity_checks = 0
        deadline = None if self.max_time_s is None else self.clock() + self.max_time_s
        budget = ob.PlannerTerminationCondition(
            lambda: self.validity_checks > self.max_validity_checks
            or (deadline is not None and self.clock() > deadline)
        )
        planner.solve(budget)
        if not problem.hasExactSolution():
            return None
        path = problem.getSolutionPath()
        if self.simplify:
            simplifier = og.PathSimplifier(self.space_information)
            simplifier.reduceVertices(path)
            simplifier.ropeShortcutPath(path)
            simplifier.collapseCloseVertices(path)
        waypoints = np.array([[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())])
        dense = densify(waypoints, self.max_step)
        if not (np.allclose(dense[0], q_start) and np.allclose(dense[-1], q_goal)):
            return None
        return dense if path_is_valid(dense, self.is_valid) else None
