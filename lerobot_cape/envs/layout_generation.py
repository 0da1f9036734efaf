"""Generator of the benchmark's shipped layouts, and `cape-make-layouts`, the CLI that writes them.

The env never imports this module: it reads the shipped files through `layouts.py`. `main` below
regenerates `lerobot_cape/envs/layout_data/<split>/<scene>.json`; a test checks that the shipped files
equal what the generator draws today.

Generation is deterministic: layout `index` of a scene is drawn from
`np.random.default_rng(<split base> + 1000 * seed_group + index)` (scenes.py: EVAL_SEED_BASE, far above
the training data's seeds, which start at 0, or VALIDATION_SEED_BASE), redrawn from the same generator
until it passes every check:

- the goal and all five initial poses are reachable by IK, inside the task region and at least
  MIN_START_GOAL_DISTANCE from each other (robot/tasks.py's task distribution);
- no obstacle comes within GOAL_KEEP_OUT (0.15 m) of the goal TCP;
- no obstacle overlaps another, the robot base, the target object, a start TCP or the robot in any
  of its five initial configurations or at the goal (at least MIN_ROBOT_CLEARANCE away);
- OMPL (robot/planning.py, RRTConnect) finds a joint path, with the TCP within the height limits,
  from every initial configuration to the goal configuration that keeps PLANNING_MARGIN of
  clearance (it plans among obstacles inflated by that margin), so the path survives the tracking
  error of a real controller (about 1 cm at 0.25 m/s).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.layouts import FORMAT_VERSION, _scene_spec, inflated, layout_file
from lerobot_cape.envs.mjcf import build_model, obstacles_model
from lerobot_cape.envs.scenes import (
    BOX,
    CYLINDER,
    LAYOUT_SPLITS,
    N_INITIAL_POSES,
    N_LAYOUTS,
    PYRAMID,
    PYRAMID_APEX_RADIUS,
    PYRAMID_GOAL_DISTANCE,
    PYRAMID_HALF_HEIGHT,
    PYRAMID_LATERAL_OFFSET,
    PYRAMID_MIN_LENGTH,
    PYRAMID_RADIUS,
    PYRAMID_ROW_SPACING,
    PYRAMID_START_DISTANCE,
    SCENE_NAMES,
    SMALL,
    WALL,
    WALL_HALF_SIZE,
    InitialPose,
    Layout,
    Obstacle,
    SceneSpec,
    SizeClass,
    layout_split,
)
from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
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
# The wall must cut every straight start-goal segment well inside its edges.
WALL_CROSSING_MARGIN = 0.04
ROBOT_CLEARANCE_ROUNDS = 20
PLANNER_BUDGET = 20_000  # validity checks per solvability query
# Draws that fail before the OMPL check cost about 0.03 s; Env1's pyramid needs a goal near one end of
# the task region (0.71 m of straight distance), so most of its draws end there (concept eval layout 3:
# no layout in 50 draws). Clutter and wall layouts, found within 50 draws, are unchanged by the bound.
MAX_ATTEMPTS = 1000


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


def _clear_of(
    obstacle: Obstacle, placed: list[Obstacle], goal_tcp: np.ndarray, start_tcps: np.ndarray
) -> bool:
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
        np.linalg.norm(xy - np.asarray(o.position[:2])) >= radius + o.footprint_radius + OBSTACLE_GAP
        for o in placed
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
    return place_obstacles(
        spec.counts, lambda size_class, others: _draw_clear(size_class, others, rng, goal_tcp, start_tcps),
        configurations)


def place_obstacles(counts, draw, configurations) -> tuple[Obstacle, ...] | None:
    """`counts`' obstacles drawn in order by `draw(size_class, others)` (None: no room), then those too close
    to the robot in one of `configurations` redrawn among the others; None if that fails."""
    classes = [size_class for size_class, count in counts for _ in range(count)]
    obstacles: list[Obstacle] = []
    for size_class in classes:
        obstacle = draw(size_class, obstacles)
        if obstacle is None:
            return None
        obstacles.append(obstacle)
    for _ in range(ROBOT_CLEARANCE_ROUNDS):
        offending = _too_close_to_robot(obstacles, configurations)
        if not offending:
            return tuple(obstacles)
        for i in sorted(offending):
            obstacle = draw(classes[i], obstacles[:i] + obstacles[i + 1 :])
            if obstacle is None:
                return None
            obstacles[i] = obstacle
    return None


def _wall(start_tcp: np.ndarray, goal_tcp: np.ndarray) -> Obstacle:
    """A wall across the straight path, centred on it, standing on the table."""
    direction = goal_tcp[:2] - start_tcp[:2]
    centre = (start_tcp[:2] + goal_tcp[:2]) / 2
    half = WALL_HALF_SIZE
    return Obstacle(
        BOX,
        (float(centre[0]), float(centre[1]), half[2]),
        half,
        float(np.arctan2(direction[1], direction[0])),
    )


def _straight_path_crosses(wall: Obstacle, start_tcp: np.ndarray, goal_tcp: np.ndarray) -> bool:
    """The straight TCP segment passes through the wall's core (its edges shrunk by a margin)."""
    core = Obstacle(
        wall.kind,
        (wall.position[0], wall.position[1], wall.position[2] - WALL_CROSSING_MARGIN / 2),
        (wall.size[0], wall.size[1] - WALL_CROSSING_MARGIN, wall.size[2] - WALL_CROSSING_MARGIN / 2),
        wall.yaw,
    )
    segment = start_tcp + np.linspace(0.0, 1.0, 200)[:, None] * (goal_tcp - start_tcp)
    return bool(np.any(core.distance(segment) == 0.0))


def pyramid(start_tcp: np.ndarray, goal_tcp: np.ndarray) -> tuple[Obstacle, ...]:
    """Env1's six cylinders on the horizontal axis from `start_tcp` to `goal_tcp`: row 3 (three)
    PYRAMID_GOAL_DISTANCE before the goal, rows 2 (two) and 1 (one) PYRAMID_ROW_SPACING further
    towards the start (scenes.py gives the scaling from D3IL)."""
    axis = goal_tcp[:2] - start_tcp[:2]
    axis = axis / np.linalg.norm(axis)
    normal = np.array([-axis[1], axis[0]])
    rows = ((0.0,), (-1.0, 1.0), (-2.0, 0.0, 2.0))  # lateral offsets in units of PYRAMID_LATERAL_OFFSET
    obstacles = []
    for row, offsets in enumerate(rows):
        along = PYRAMID_GOAL_DISTANCE + (2 - row) * PYRAMID_ROW_SPACING
        radius = PYRAMID_APEX_RADIUS if row == 0 else PYRAMID_RADIUS
        for offset in offsets:
            x, y = goal_tcp[:2] - along * axis + offset * PYRAMID_LATERAL_OFFSET * normal
            obstacles.append(
                Obstacle(CYLINDER, (float(x), float(y), PYRAMID_HALF_HEIGHT), (radius, PYRAMID_HALF_HEIGHT))
            )
    return tuple(obstacles)


def _before_the_pyramid(obstacles: tuple[Obstacle, ...], tcp: np.ndarray, goal_tcp: np.ndarray) -> bool:
    """A start for the pyramid: at least PYRAMID_START_DISTANCE before row 1 along the axis, within
    the rows' lateral span (so the straight path crosses all three rows), and its straight TCP
    segment to the goal runs through an obstacle (the obstacle-free path collides)."""
    apex, row3_middle = np.asarray(obstacles[0].position[:2]), np.asarray(obstacles[4].position[:2])
    axis = (row3_middle - apex) / np.linalg.norm(row3_middle - apex)
    normal = np.array([-axis[1], axis[0]])
    along, lateral = (tcp[:2] - apex) @ axis, (tcp[:2] - apex) @ normal
    if along > -PYRAMID_START_DISTANCE or abs(lateral) > 2 * PYRAMID_LATERAL_OFFSET:
        return False
    return straight_path_hits(obstacles, tcp, goal_tcp)


def straight_path_hits(obstacles: tuple[Obstacle, ...], start_tcp: np.ndarray, goal_tcp: np.ndarray) -> bool:
    """The straight TCP segment from start to goal runs through at least one obstacle."""
    segment = start_tcp + np.linspace(0.0, 1.0, 200)[:, None] * (goal_tcp - start_tcp)
    return any(np.any(o.distance(segment) == 0.0) for o in obstacles)


def _pyramid_clear(obstacles: tuple[Obstacle, ...], goal_tcp: np.ndarray) -> bool:
    """The rules clutter obeys (base, target, goal keep-outs), which the pyramid's position alone decides."""
    return all(_clear_of(o, [], goal_tcp, np.empty((0, 3))) for o in obstacles)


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


def _solvable(layout: Layout, seed: int) -> bool:
    model = build_model(layout)
    checker = PandaKinematics(model)
    monitor = ContactMonitor(model)
    if not _robot_clear(checker, monitor, layout.goal_qpos):
        return False
    if not all(_robot_clear(checker, monitor, p.qpos) for p in layout.initial_poses):
        return False
    # Imported here so that loading the shipped layouts never imports OMPL.
    from lerobot_cape.robot.planning import JointSpacePlanner

    margin_checker = PandaKinematics(build_model(inflated(layout)))
    # Existence is all that is checked, so no shortcutting of the path found.
    planner = JointSpacePlanner(
        margin_checker.is_valid, planner="RRTConnect", simplify=False, max_validity_checks=PLANNER_BUDGET
    )
    return all(
        planner.plan(np.asarray(p.qpos), np.asarray(layout.goal_qpos), seed=seed + k) is not None
        for k, p in enumerate(layout.initial_poses)
    )


# --- generation ---------------------------------------------------------------------------------


def _draw_starts(first: InitialPose, rng, goal, free, accept) -> list[InitialPose] | None:
    starts = [first]
    while len(starts) < N_INITIAL_POSES:
        start = _draw_start(rng, goal, free, accept)
        if start is None:
            return None
        starts.append(start)
    return starts


def _draw_layout(spec: SceneSpec, index: int, rng: np.random.Generator, seed: int, free: PandaKinematics):
    task = sample_task(rng, free)
    goal = task.goal_pose
    first = InitialPose(tuple(float(v) for v in task.start_q), tuple(float(v) for v in task.start_pose))
    if spec.kind == PYRAMID:
        # The pyramid needs PYRAMID_MIN_LENGTH (0.71 m) of horizontal start-goal distance, which most
        # of the task distribution's pairs lack: the first start is redrawn for this goal until it has it.
        def far(tcp):
            return np.linalg.norm(tcp[:2] - goal[:2]) >= PYRAMID_MIN_LENGTH

        if not far(task.start_pose[:3]):
            first = _draw_start(rng, goal, free, far)
            if first is None:
                return None
        obstacles = pyramid(np.asarray(first.tcp_pose[:3]), goal[:3])
        if not _pyramid_clear(obstacles, goal[:3]):
            return None
        starts = _draw_starts(
            first, rng, goal, free, lambda tcp: _before_the_pyramid(obstacles, tcp, goal[:3])
        )
        if starts is None:
            return None
    elif spec.kind == WALL:
        wall = _wall(task.start_pose[:3], goal[:3])
        starts = _draw_starts(first, rng, goal, free, lambda tcp: _straight_path_crosses(wall, tcp, goal[:3]))
        if starts is None:
            return None
        if np.any(wall.distance(np.array([s.tcp_pose[:3] for s in starts])) < START_KEEP_OUT):
            return None
        obstacles = (wall,)
    else:
        starts = _draw_starts(first, rng, goal, free, lambda tcp: True)
        if starts is None:
            return None
        start_tcps = np.array([s.tcp_pose[:3] for s in starts])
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
    """Draws layout `index` of `scene` and redraws it until every episode of it is solvable (OMPL)."""
    spec = _scene_spec(scene)
    seed = LAYOUT_SPLITS[layout_split(split)] + 1000 * spec.seed_group + index
    rng = np.random.default_rng(seed)
    free = PandaKinematics()
    for attempt in range(MAX_ATTEMPTS):
        layout = _draw_layout(spec, index, rng, seed, free)
        if layout is not None and _solvable(layout, seed=seed * 10 + attempt):
            return layout
    raise RuntimeError(
        f"generate_layout: no solvable layout for scene {scene!r} index {index} in {MAX_ATTEMPTS} draws"
    )


# --- writing the shipped layouts ---------------------------------------------------------------


def _versions() -> dict:
    from importlib.metadata import version

    return {name: version(name) for name in ("ompl", "mujoco", "mink", "numpy")}


def write_layouts(scene: str, split: str, layouts: list[Layout], root: Path | None = None) -> Path:
    """Writes one scene's layouts of one split as the loader reads them."""
    path = layout_file(scene, split, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = json.dumps(
        {"format": FORMAT_VERSION, "scene": scene, "split": split, "generated_with": _versions()}
    )
    # One layout per line: a regenerated file's diff shows which layouts changed.
    rows = ",\n".join(layout.dumps() for layout in layouts)
    path.write_text(f'{header[:-1]}, "layouts": [\n{rows}\n]}}\n')
    return path


def _generate_job(job: tuple[str, str, int]) -> tuple[str, str, int, Layout, float]:
    scene, split, index = job
    started = time.perf_counter()
    layout = generate_layout(scene, index, split)
    return scene, split, index, layout, time.perf_counter() - started


def main(argv: list[str] | None = None) -> None:
    """`cape-make-layouts`: regenerate the shipped layouts (every scene and split by default)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--scenes", nargs="+", default=list(SCENE_NAMES), choices=SCENE_NAMES)
    parser.add_argument("--splits", nargs="+", default=list(LAYOUT_SPLITS), choices=list(LAYOUT_SPLITS))
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="write under this folder instead of the package's layout_data/ (to compare)",
    )
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="layouts generated in parallel")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs: expected a positive int, got {args.jobs}")
    jobs = [
        (scene, split, index) for scene in args.scenes for split in args.splits for index in range(N_LAYOUTS)
    ]
    results: dict[tuple[str, str], dict[int, Layout]] = {}
    started = time.perf_counter()
    # spawn: a fresh interpreter per worker rather than a fork of one that may hold OMPL or EGL state.
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
        for done, (scene, split, index, layout, seconds) in enumerate(pool.map(_generate_job, jobs), start=1):
            results.setdefault((scene, split), {})[index] = layout
            print(
                f"[cape-make-layouts] {done}/{len(jobs)} {split} {scene} {index:2d} in {seconds:.1f} s",
                flush=True,
            )
            if len(results[(scene, split)]) == N_LAYOUTS:
                by_index = results[(scene, split)]
                path = write_layouts(scene, split, [by_index[i] for i in range(N_LAYOUTS)], args.out)
                print(f"[cape-make-layouts] wrote {path}", flush=True)
    print(
        f"[cape-make-layouts] {len(jobs)} layouts in {time.perf_counter() - started:.0f} s, {args.jobs} jobs"
    )


if __name__ == "__main__":
    main()
