"""Sampling the benchmark layouts and checking that every episode of them can be solved.

`get_layout(scene, index)` is deterministic: layout `index` of scene Env<n> is drawn from
`np.random.default_rng(EVAL_SEED_BASE + 1000 * n + index)` (far above the training data's seeds,
which start at 0; VALIDATION_SEED_BASE instead under CAPE_LAYOUT_SPLIT=validation), redrawn from the
same generator until it passes every check:

- the goal and all five initial poses are reachable by IK, inside the task region and at least
  MIN_START_GOAL_DISTANCE from each other (robot/tasks.py's task distribution);
- no obstacle comes within GOAL_KEEP_OUT (0.15 m) of the goal TCP;
- no obstacle overlaps another, the robot base, the target object, a start TCP or the robot in any
  of its five initial configurations or at the goal (at least MIN_ROBOT_CLEARANCE away);
- OMPL (robot/planning.py, RRTConnect) finds a joint path, with the TCP within the height limits,
  from every initial configuration to the goal configuration that keeps PLANNING_MARGIN of
  clearance (it plans among obstacles inflated by that margin), so the path survives the tracking
  error of a real controller (about 1 cm at 0.25 m/s).

Checks cost about a second per layout, so layouts are cached: in memory and as JSON files under
`$CAPE_LAYOUT_CACHE` (default `~/.cache/lerobot_cape/layouts`), named by a fingerprint of the code
that generates them, so a change to the generator or the robot model never reuses stale layouts.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from lerobot_cape.envs import contacts, mjcf
from lerobot_cape.envs import scenes as scenes_module
from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.mjcf import build_model, obstacles_model
from lerobot_cape.envs.scenes import (
    BOX,
    CONCEPT_WALL_HALF_SIZE,
    CYLINDER,
    LAYOUT_SPLITS,
    N_INITIAL_POSES,
    N_LAYOUTS,
    SCENES,
    InitialPose,
    Layout,
    Obstacle,
    SMALL,
    SceneSpec,
    SizeClass,
    layout_split,
)
from lerobot_cape.robot import ik, kinematics, panda_model, planning, tasks, workspace
from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.planning import JointSpacePlanner
from lerobot_cape.robot.tasks import START_HEIGHT_RANGE, sample_task, sample_tcp_pose, seed_configuration
from lerobot_cape.robot.workspace import MIN_START_GOAL_DISTANCE, TASK_X_RANGE, TASK_Y_RANGE

# Obstacles stand over the task region and a margin around it, so clutter surrounds every path.
OBSTACLE_X_RANGE = (TASK_X_RANGE[0] - 0.05, TASK_X_RANGE[1] + 0.05)
OBSTACLE_Y_RANGE = (TASK_Y_RANGE[0] - 0.05, TASK_Y_RANGE[1] + 0.05)
BASE_KEEP_OUT = 0.25  # m, from the robot base axis to any obstacle's footprint
TARGET_KEEP_OUT = 0.06  # m, from the target object's centre to any obstacle's footprint
START_KEEP_OUT = 0.05  # m, from a start TCP to any obstacle
# m, from the goal TCP to any obstacle: the target stands apart from the clutter by more than the
# end-effector sphere the policy guards (r + epsilon = 0.14 m), so reaching it never means entering
# the cost's region (measured before this rule: 95-100 % of Env2-4 goals within 0.14 m, where every
# guided planner hovered short of the goal).
GOAL_KEEP_OUT = 0.15
OBSTACLE_GAP = 0.01  # m between footprints of neighbouring obstacles
PATH_BAND = 0.1  # m, how far to the side of a straight start-goal path a medium or large obstacle stands
MIN_ROBOT_CLEARANCE = 0.025  # m, robot to obstacles in the initial and goal configurations
PLANNING_MARGIN = 0.02  # m, clearance the solvability check's path keeps from every obstacle
# The concept wall must cut every straight start-goal segment well inside its edges.
CONCEPT_CROSSING_MARGIN = 0.04
ROBOT_CLEARANCE_ROUNDS = 20
PLANNER_BUDGET = 20_000  # validity checks per solvability query
MAX_ATTEMPTS = 50

_GENERATOR_MODULES = (scenes_module, mjcf, contacts, tasks, workspace, ik, kinematics, planning, panda_model)


@functools.cache
def _fingerprint() -> str:
    source = "".join(inspect.getsource(m) for m in _GENERATOR_MODULES)
    source += inspect.getsource(inspect.getmodule(_fingerprint))
    return hashlib.sha256(source.encode()).hexdigest()[:12]


def _cache_dir() -> Path:
    return Path(os.environ.get("CAPE_LAYOUT_CACHE", Path.home() / ".cache" / "lerobot_cape" / "layouts"))


# --- obstacle placement -------------------------------------------------------------------------


def _random_xy(size_class: SizeClass, rng: np.random.Generator, target_xy, start_tcps) -> np.ndarray:
    """Small obstacles anywhere over the region; medium and large ones across the way from a
    random start to the goal (middle part of the straight segment, up to PATH_BAND to either
    side), where they block the direct path rather than stand aside."""
    if size_class is SMALL:
        return np.array([rng.uniform(*OBSTACLE_X_RANGE), rng.uniform(*OBSTACLE_Y_RANGE)])
    start = start_tcps[rng.integers(len(start_tcps)), :2]
    direction = np.asarray(target_xy) - start
    normal = np.array([-direction[1], direction[0]]) / np.linalg.norm(direction)
    xy = start + rng.uniform(0.3, 0.7) * direction + rng.uniform(-PATH_BAND, PATH_BAND) * normal
    return np.clip(xy, [OBSTACLE_X_RANGE[0], OBSTACLE_Y_RANGE[0]], [OBSTACLE_X_RANGE[1], OBSTACLE_Y_RANGE[1]])


def _random_obstacle(size_class: SizeClass, rng: np.random.Generator, target_xy, start_tcps) -> Obstacle:
    kind = BOX if rng.uniform() < 0.5 else CYLINDER
    half_height = rng.uniform(*size_class.height) / 2
    x, y = _random_xy(size_class, rng, target_xy, start_tcps)
    if kind == BOX:
        size = (rng.uniform(*size_class.half_footprint), rng.uniform(*size_class.half_footprint), half_height)
    else:
        size = (rng.uniform(*size_class.half_footprint), half_height)
    yaw = float(rng.uniform(0, np.pi))
    return Obstacle(kind, (float(x), float(y), float(half_height)), tuple(float(s) for s in size), yaw)


def _clear_of(obstacle: Obstacle, placed: list[Obstacle], goal_tcp: np.ndarray, start_tcps: np.ndarray) -> bool:
    xy, radius = np.asarray(obstacle.position[:2]), obstacle.footprint_radius
    if np.linalg.norm(xy) - radius < BASE_KEEP_OUT:
        return False
    if np.linalg.norm(xy - goal_tcp[:2]) - radius < TARGET_KEEP_OUT:
        return False
    if obstacle.distance(goal_tcp[None])[0] < GOAL_KEEP_OUT:
        return False
    if np.any(obstacle.distance(start_tcps) < START_KEEP_OUT):
        return False
    return all(
        np.linalg.norm(xy - np.asarray(o.position[:2])) >= radius + o.footprint_radius + OBSTACLE_GAP for o in placed
    )


def _draw_clear(size_class: SizeClass, others: list[Obstacle], rng, goal_tcp, start_tcps) -> Obstacle | None:
    for _ in range(200):
        candidate = _random_obstacle(size_class, rng, goal_tcp[:2], start_tcps)
        if _clear_of(candidate, others, goal_tcp, start_tcps):
            return candidate
    return None


def _too_close_to_robot(obstacles: list[Obstacle], configurations: list) -> set[int]:
    """Indices of obstacles closer than MIN_ROBOT_CLEARANCE to the robot in any of `configurations`."""
    model = obstacles_model(tuple(obstacles))
    checker, monitor = PandaKinematics(model), ContactMonitor(model)
    close: set[int] = set()
    for q in configurations:
        checker.fk(np.asarray(q))  # places the geoms
        close |= monitor.obstacles_closer_than(checker.data, MIN_ROBOT_CLEARANCE)
    return close


def _place_clutter(spec: SceneSpec, rng, goal_tcp, start_tcps, configurations) -> tuple[Obstacle, ...] | None:
    """Largest obstacles first, each redrawn until it is clear of the base, target, starts and the
    obstacles before it; then those too close to the robot in a start or goal configuration are
    redrawn (rather than the whole layout: with 27 obstacles one of them nearly always is)."""
    classes = [size_class for size_class, count in spec.counts for _ in range(count)]
    obstacles: list[Obstacle] = []
    for size_class in classes:
        obstacle = _draw_clear(size_class, obstacles, rng, goal_tcp, start_tcps)
        if obstacle is None:
            return None
        obstacles.append(obstacle)
    for _ in range(ROBOT_CLEARANCE_ROUNDS):
        offending = _too_close_to_robot(obstacles, configurations)
        if not offending:
            return tuple(obstacles)
        for i in sorted(offending):
            others = obstacles[:i] + obstacles[i + 1 :]
            obstacle = _draw_clear(classes[i], others, rng, goal_tcp, start_tcps)
            if obstacle is None:
                return None
            obstacles[i] = obstacle
    return None


def _concept_wall(start_tcp: np.ndarray, goal_tcp: np.ndarray) -> Obstacle:
    """A wall across the straight path, centred on it, standing on the table."""
    direction = goal_tcp[:2] - start_tcp[:2]
    centre = (start_tcp[:2] + goal_tcp[:2]) / 2
    half = CONCEPT_WALL_HALF_SIZE
    return Obstacle(BOX, (float(centre[0]), float(centre[1]), half[2]), half, float(np.arctan2(direction[1], direction[0])))


def _straight_path_crosses(wall: Obstacle, start_tcp: np.ndarray, goal_tcp: np.ndarray) -> bool:
    """The straight TCP segment passes through the wall's core (its edges shrunk by a margin)."""
    core = Obstacle(
        wall.kind,
        (wall.position[0], wall.position[1], wall.position[2] - CONCEPT_CROSSING_MARGIN / 2),
        (wall.size[0], wall.size[1] - CONCEPT_CROSSING_MARGIN, wall.size[2] - CONCEPT_CROSSING_MARGIN / 2),
        wall.yaw,
    )
    segment = start_tcp + np.linspace(0.0, 1.0, 200)[:, None] * (goal_tcp - start_tcp)
    return bool(np.any(core.distance(segment) == 0.0))


# --- robot-side checks --------------------------------------------------------------------------


def _reachable_start(pose: np.ndarray, free: PandaKinematics) -> np.ndarray | None:
    result = solve_ik(pose, seed_configuration(pose))
    return result.q if result.reached and free.is_valid(result.q) else None


def _draw_start(rng, goal_pose, free, accept=lambda tcp: True, tries: int = 400):
    for _ in range(tries):
        pose = sample_tcp_pose(rng, START_HEIGHT_RANGE)
        if np.linalg.norm(pose[:3] - goal_pose[:3]) < MIN_START_GOAL_DISTANCE or not accept(pose[:3]):
            continue
        q = _reachable_start(pose, free)
        if q is not None:
            return InitialPose(tuple(float(v) for v in q), tuple(float(v) for v in pose))
    return None


def _robot_clear(checker: PandaKinematics, monitor: ContactMonitor, q) -> bool:
    if not checker.is_valid(np.asarray(q)):
        return False
    checker.fk(np.asarray(q))  # places the geoms for the distance query
    return monitor.clearance(checker.data) >= MIN_ROBOT_CLEARANCE


def inflated(layout: Layout, margin: float = PLANNING_MARGIN) -> Layout:
    """The layout with every obstacle grown by `margin` sideways and upwards (still on the table).

    A robot configuration that does not touch the inflated obstacles keeps at least `margin` from
    the real ones (a grown box contains the box's Minkowski sum with a ball).
    """
    grown = []
    for o in layout.obstacles:
        size = tuple(s + margin for s in o.size[:-1]) + (o.size[-1] + margin / 2,)
        grown.append(Obstacle(o.kind, (o.position[0], o.position[1], size[-1]), size, o.yaw))
    return dataclasses.replace(layout, obstacles=tuple(grown))


def _solvable(layout: Layout, seed: int) -> bool:
    model = build_model(layout)
    checker = PandaKinematics(model)
    monitor = ContactMonitor(model)
    if not _robot_clear(checker, monitor, layout.goal_qpos):
        return False
    if not all(_robot_clear(checker, monitor, p.qpos) for p in layout.initial_poses):
        return False
    margin_checker = PandaKinematics(build_model(inflated(layout)))
    # Existence is all that is checked, so no shortcutting of the path found.
    planner = JointSpacePlanner(
        margin_checker.is_valid, planner="RRTConnect", simplify=False, max_validity_checks=PLANNER_BUDGET
    )
    return all(
        planner.plan(np.asarray(p.qpos), np.asarray(layout.goal_qpos), seed=seed + k) is not None
        for k, p in enumerate(layout.initial_poses)
    )


# --- layouts ------------------------------------------------------------------------------------


def _draw_layout(spec: SceneSpec, index: int, rng: np.random.Generator, seed: int, free: PandaKinematics):
    task = sample_task(rng, free)
    goal = task.goal_pose
    first = InitialPose(tuple(float(v) for v in task.start_q), tuple(float(v) for v in task.start_pose))
    starts = [first]
    wall = _concept_wall(task.start_pose[:3], goal[:3]) if spec.is_concept else None
    accept = (lambda tcp: _straight_path_crosses(wall, tcp, goal[:3])) if wall is not None else (lambda tcp: True)
    while len(starts) < N_INITIAL_POSES:
        start = _draw_start(rng, goal, free, accept)
        if start is None:
            return None
        starts.append(start)
    start_tcps = np.array([s.tcp_pose[:3] for s in starts])
    if wall is not None:
        if np.any(wall.distance(start_tcps) < START_KEEP_OUT):
            return None
        obstacles = (wall,)
    else:
        configurations = [task.goal_q] + [s.qpos for s in starts]
        obstacles = _place_clutter(spec, rng, np.asarray(goal[:3]), start_tcps, configurations)
        if obstacles is None:
            return None
    target = (float(goal[0]), float(goal[1]), float(goal[2]))
    return Layout(
        scene=spec.name,
        index=index,
        seed=seed,
        obstacles=obstacles,
        target_position=target,
        goal_pose=tuple(float(v) for v in goal),
        goal_qpos=tuple(float(v) for v in task.goal_q),
        initial_poses=tuple(starts),
    )


def generate_layout(scene: str, index: int, split: str = "eval") -> Layout:
    """Draws layout `index` of `scene` and redraws it until every episode of it is solvable."""
    spec = SCENES[scene]
    seed = LAYOUT_SPLITS[split] + 1000 * spec.index + index
    rng = np.random.default_rng(seed)
    free = PandaKinematics()
    for attempt in range(MAX_ATTEMPTS):
        layout = _draw_layout(spec, index, rng, seed, free)
        if layout is not None and _solvable(layout, seed=seed * 10 + attempt):
            return layout
    raise RuntimeError(f"generate_layout: no solvable layout for scene {scene!r} index {index} in {MAX_ATTEMPTS} draws")


def get_layout(scene: str, index: int) -> Layout:
    """Layout `index` (0..19) of `scene` in the current split (`layout_split()`), cached."""
    return _get_layout(scene, index, layout_split())


@functools.cache
def _get_layout(scene: str, index: int, split: str) -> Layout:
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
    if not 0 <= index < N_LAYOUTS:
        raise ValueError(f"index: expected a layout index in [0, {N_LAYOUTS}), got {index}")
    path = _cache_dir() / f"{scene}_{index:02d}-{split}-{_fingerprint()}.json"
    if path.exists():
        return Layout.from_json(json.loads(path.read_text()))
    layout = generate_layout(scene, index, split)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Write-then-rename: workers of an AsyncVectorEnv may generate the same layout at once.
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as f:
        f.write(layout.dumps())
    os.replace(f.name, path)
    return layout
