"""Generator of the moving scenes' shipped layouts (`crossing`, `late`) and the checks that froze them.

`python -m lerobot_cape.envs.moving_layouts` writes `layout_data/<split>/{crossing,late}.json`;
`--check` replays every episode in the env and prints the validity and difficulty counts
(docs/benchmark.md, "Moving obstacles").

Layout i of a moving scene is drawn from `np.random.default_rng(<split base> + 1000 * seed_group + i)`
(crossing 6, late 7): a goal and five initial poses from the task distribution, the moving obstacles,
then Env3's (medium) static clutter with Env3's rules around their swept volumes; redrawn from the same
generator until:

- each moving obstacle's swept volume (every place it ever is) keeps the static scenes' keep-outs: the
  robot base (0.25 m), the target (0.06 m), the goal TCP (0.15 m), every start TCP (0.05 m), the static
  obstacles and the other moving ones (0.01 m), and MIN_ROBOT_CLEARANCE (0.025 m) from the robot parked
  in each initial configuration and at the goal, so no obstacle ever touches the parked robot;
- the oracle (moving_oracle.py, the `ompl_oracle` planner) finds a space-time plan for all five
  episodes, with the RRT seed the policy uses (`oracle_seed`), and each plan succeeds when the env plays it.

Every moving obstacle has a footprint of its size class and a full height of 0.28 - 0.36 m
(moving_obstacles.MOVING_HEIGHT): too tall to pass over under the TCP's 0.3 m ceiling with the 0.02 m
planning margin.

Placement, planner-agnostic: each moving obstacle crosses (crossing) or stops on (late) the straight
start-goal segment of its own initial pose, timed against an arm that leaves that start at t = 0 in a
straight line at the benchmark's pace (`straight_arrival`); of CANDIDATES draws, the valid one whose swept
volume (crossing) or rest position (late) comes within CORRIDOR_HALF_WIDTH of the most straight
start-goal segments is kept.

- crossing: one medium and one small obstacle on lanes 0.2 - 0.3 m long through a point 25 - 55 % along
  a start-goal segment, within 0.4 rad of square to it, back and forth at 0.1 - 0.3 m/s, on that point
  (give or take TIMING_JITTER) when the straight arm is; boxes aligned with their lane.
- late: one medium obstacle standing beside every straight start-goal segment (CORRIDOR_HALF_WIDTH clear
  of each) that waits 0.5 - 1.0 s, then slides 0.2 - 0.35 m onto a segment 45 - 75 % along it, to stop
  LATE_LEAD before the straight arm gets there (its speed clipped to 0.1 - 0.3 m/s), and stays.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from lerobot_cape.envs.contacts import ContactMonitor

# Env3's placement rules, reused rather than copied so the two scenes' clutter cannot drift apart.
from lerobot_cape.envs.layout_generation import (
    BASE_KEEP_OUT,
    GOAL_KEEP_OUT,
    MIN_ROBOT_CLEARANCE,
    OBSTACLE_GAP,
    START_KEEP_OUT,
    TARGET_KEEP_OUT,
    _clear_of,
    _draw_starts,
    _random_obstacle,
    place_obstacles,
    write_layouts,
)
from lerobot_cape.envs.mjcf import obstacles_model
from lerobot_cape.envs.moving_obstacles import (
    MOVING_SCENES,
    MovingObstacle,
    MovingSceneSpec,
    check_moving_layout,
)
from lerobot_cape.envs.moving_oracle import oracle_seed, plan_space_time
from lerobot_cape.envs.scenes import (
    BOX,
    CYLINDER,
    LAYOUT_SPLITS,
    MOVING_SCENE_NAMES,
    N_EPISODES,
    N_LAYOUTS,
    SCENES,
    InitialPose,
    Layout,
    Obstacle,
    SizeClass,
    layout_split,
)
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.tasks import sample_task

MAX_ATTEMPTS = 1000
CANDIDATES = 60  # valid draws per moving obstacle, the one nearest the most corridors kept
CORRIDOR_HALF_WIDTH = 0.05  # m: a segment within this of an obstacle counts as blocked by it
TABLE_X, TABLE_Y = (0.0, 1.1), (-0.7, 0.7)  # m, where a swept footprint may lie (on the table)
CROSSING_AT = (0.25, 0.55)  # fraction of the start-goal segment where a lane crosses it (beyond 0.55 the
# goal's keep-out rejects most points)
CROSSING_SKEW = 0.4  # rad, largest angle between a lane and the segment's normal
CROSSING_HALF_LENGTH = (0.1, 0.15)  # m, how far a lane may reach to either side of its crossing point
MIN_LANE_LENGTH = 0.2  # m of centre travel
LANE_STEP = 0.02  # m, a lane grows by this much while the obstacle at its end keeps every keep-out
LATE_AT = (0.45, 0.75)  # fraction of the start-goal segment where the late obstacle stops
LATE_LEAD = (0.2, 0.6)  # s, how long before the straight arm the late obstacle is there
NOMINAL_SPEED = 0.25  # m/s, the TCP pace of every planner (0.025 m waypoints per 0.1 s control period)
NOMINAL_LAG = 0.2  # s, the servos' lag behind the targets
TIMING_JITTER = 0.3  # s, spread of a crossing obstacle's arrival around the straight arm's
LATE_TRAVEL = (0.2, 0.35)  # m, how far it slides
LATE_SKEW = 0.3  # rad, largest angle between its slide and the segment's normal


# --- drawing -----------------------------------------------------------------------------------


def _shape(size_class: SizeClass, spec: MovingSceneSpec, rng: np.random.Generator, direction_angle: float):
    """A footprint of `size_class`, the scene's moving height (moving_obstacles.MOVING_HEIGHT)."""
    kind = BOX if rng.uniform() < 0.5 else CYLINDER
    half_height = rng.uniform(*spec.height_range) / 2
    if kind == BOX:
        size = (rng.uniform(*size_class.half_footprint), rng.uniform(*size_class.half_footprint), half_height)
        yaw = direction_angle + (np.pi / 2 if rng.uniform() < 0.5 else 0.0)
    else:
        size = (rng.uniform(*size_class.half_footprint), half_height)
        yaw = 0.0
    return kind, tuple(float(s) for s in size), float(np.mod(yaw, np.pi))


def _rotate(vector: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * vector[0] - s * vector[1], s * vector[0] + c * vector[1]])


def _segment_point(start_xy: np.ndarray, goal_xy: np.ndarray, fraction: float):
    """(point at `fraction` along the segment, unit direction, unit normal)."""
    direction = (goal_xy - start_xy) / np.linalg.norm(goal_xy - start_xy)
    return start_xy + fraction * (goal_xy - start_xy), direction, np.array([-direction[1], direction[0]])


def straight_arrival(start_xy: np.ndarray, point_xy: np.ndarray) -> float:
    """When (s) an arm that leaves `start_xy` at t = 0 at the benchmark's pace reaches `point_xy` in a
    straight line: how every planner's motion is timed when the moving obstacles are drawn."""
    return NOMINAL_LAG + float(np.linalg.norm(np.asarray(point_xy) - start_xy)) / NOMINAL_SPEED


def _crossing_candidate(size_class, spec: MovingSceneSpec, rng, k, starts_xy, goal_xy, layout, placed):
    """A lane through a point of start k's straight segment, grown from it to either side (LANE_STEP at a
    time, up to a random half-length) while the obstacle keeps every keep-out; None if it cannot move
    MIN_LANE_LENGTH. Its phase puts it on the crossing point, give or take TIMING_JITTER, when a straight
    arm from start k would be there."""
    point, _, normal = _segment_point(starts_xy[k], goal_xy, rng.uniform(*CROSSING_AT))
    lane = _rotate(normal, rng.uniform(-CROSSING_SKEW, CROSSING_SKEW))
    kind, size, yaw = _shape(size_class, spec, rng, float(np.arctan2(lane[1], lane[0])))
    z = size[-1]
    reach = []
    for sign in (-1.0, 1.0):
        limit, extent = rng.uniform(*CROSSING_HALF_LENGTH), 0.0
        while extent + LANE_STEP <= limit:
            xy = point + sign * (extent + LANE_STEP) * lane
            if not _clear_at(Obstacle(kind, (float(xy[0]), float(xy[1]), z), size, yaw), layout, placed):
                break
            extent += LANE_STEP
        reach.append(extent)
    if not _clear_at(Obstacle(kind, (float(point[0]), float(point[1]), z), size, yaw), layout, placed):
        return None
    if sum(reach) < MIN_LANE_LENGTH:
        return None
    a, b = point - reach[0] * lane, point + reach[1] * lane
    speed = float(rng.uniform(*spec.speed_range))
    length = sum(reach)
    # On the way out (a -> b) or back, at the crossing point at the straight arm's arrival.
    along = reach[0] if rng.uniform() < 0.5 else 2 * length - reach[0]
    arrival = straight_arrival(starts_xy[k], point) + rng.uniform(-TIMING_JITTER, TIMING_JITTER)
    phase = float(np.mod(along / speed - arrival, 2 * length / speed))
    return MovingObstacle(kind, size, yaw, (float(a[0]), float(a[1]), z), (float(b[0]), float(b[1]), z), speed,
                          phase=phase, repeat=True)


def _late_candidate(size_class, spec: MovingSceneSpec, rng, k, starts_xy, goal_xy, layout, placed):
    """Stops on start k's straight segment LATE_LEAD before a straight arm from start k would get there (or
    as near that as the scene's speed range allows), after waiting a delay and sliding in from beside the
    segment."""
    rest, _, normal = _segment_point(starts_xy[k], goal_xy, rng.uniform(*LATE_AT))
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    slide = _rotate(side * normal, rng.uniform(-LATE_SKEW, LATE_SKEW))
    travel = rng.uniform(*LATE_TRAVEL)
    start = rest + travel * slide
    kind, size, yaw = _shape(size_class, spec, rng, float(np.arctan2(slide[1], slide[0])))
    z = size[-1]
    delay = float(rng.uniform(*spec.delay_range))
    stops = straight_arrival(starts_xy[k], rest) - rng.uniform(*LATE_LEAD)
    # As close to that as the scene's speed range allows.
    speed = np.clip(travel / max(stops - delay, 1e-3), *spec.speed_range)
    return MovingObstacle(kind, size, yaw, (float(start[0]), float(start[1]), z), (float(rest[0]), float(rest[1]), z),
                          float(speed), delay=delay, repeat=False)


def _segments(layout: Layout, height: float = 0.0) -> list[np.ndarray]:
    """Each initial pose's straight start-goal segment, sampled every cm, at `height` above the table."""
    goal = np.asarray(layout.goal_pose[:2])
    segments = []
    for pose in layout.initial_poses:
        start = np.asarray(pose.tcp_pose[:2])
        n = max(2, int(np.linalg.norm(goal - start) / 0.01))
        xy = start + np.linspace(0.0, 1.0, n)[:, None] * (goal - start)
        segments.append(np.column_stack([xy, np.full(n, height)]))
    return segments


def corridors_blocked(obstacle: Obstacle, layout: Layout) -> int:
    """How many straight start-goal segments (at table height) pass within CORRIDOR_HALF_WIDTH of `obstacle`."""
    return sum(int(obstacle.distance(segment).min() <= CORRIDOR_HALF_WIDTH) for segment in _segments(layout))


def _footprint_samples(obstacle: Obstacle, n: int = 12) -> np.ndarray:
    """Points over a box's footprint (at half height), to test two swept boxes apart."""
    u = np.linspace(-1.0, 1.0, n)
    grid = np.array([(a, b, 0.0) for a in u for b in u]) * np.array([obstacle.size[0], obstacle.size[1], 0.0])
    return grid @ obstacle.rotation().T + np.asarray(obstacle.position)


def _clear_at(obstacle: Obstacle, layout: Layout, placed: list[MovingObstacle]) -> bool:
    """The obstacle standing here keeps every keep-out but the robot's (the lane growing test)."""
    return _clear_volume(obstacle, layout, placed)


def _clear_geometry(m: MovingObstacle, layout: Layout, placed: list[MovingObstacle]) -> bool:
    """The swept volume keeps every keep-out (module docstring) but the robot's, and stays on the table."""
    if not _clear_volume(m.swept(), layout, placed):
        return False
    # At t = 0 the late obstacle stands beside every straight start-goal segment.
    return m.repeat or not corridors_blocked(m.at(0.0), layout)


def _clear_volume(swept: Obstacle, layout: Layout, placed: list[MovingObstacle]) -> bool:
    z = swept.position[2]
    corners = _footprint_samples(swept, 2)
    if not (np.all((corners[:, 0] >= TABLE_X[0]) & (corners[:, 0] <= TABLE_X[1]))
            and np.all((corners[:, 1] >= TABLE_Y[0]) & (corners[:, 1] <= TABLE_Y[1]))):
        return False
    target = layout.target_position
    points = np.array([[0.0, 0.0, z], [target[0], target[1], z], layout.goal_pose[:3]])
    to_base, to_target, to_goal = swept.distance(points)
    if to_base < BASE_KEEP_OUT or to_target < TARGET_KEEP_OUT or to_goal < GOAL_KEEP_OUT:
        return False
    starts = np.array([p.tcp_pose[:3] for p in layout.initial_poses])
    if swept.distance(starts).min() < START_KEEP_OUT:
        return False
    if layout.obstacles:
        centres = np.array([(o.position[0], o.position[1], z) for o in layout.obstacles])
        radii = np.array([o.footprint_radius for o in layout.obstacles])
        if np.any(swept.distance(centres) < radii + OBSTACLE_GAP):
            return False
    for other in placed:
        samples = _footprint_samples(other.swept())
        samples[:, 2] = z
        if swept.distance(samples).min() < OBSTACLE_GAP:
            return False
    return True


def _clear_of_parked_robot(moving: tuple[MovingObstacle, ...], layout: Layout) -> bool:
    """No swept volume within MIN_ROBOT_CLEARANCE of the robot at any initial configuration or the goal."""
    model = obstacles_model(tuple(m.swept() for m in moving))
    checker, monitor = PandaKinematics(model), ContactMonitor(model)
    for q in [p.qpos for p in layout.initial_poses] + [layout.goal_qpos]:
        checker.fk(np.asarray(q))
        if monitor.obstacles_closer_than(checker.data, MIN_ROBOT_CLEARANCE):
            return False
    return True


def _draw_moving(spec: MovingSceneSpec, layout: Layout, rng) -> tuple[MovingObstacle, ...] | None:
    starts_xy = np.array([p.tcp_pose[:2] for p in layout.initial_poses])
    goal_xy = np.asarray(layout.goal_pose[:2])
    candidate = _crossing_candidate if spec.repeat else _late_candidate
    placed: list[MovingObstacle] = []
    # Each moving obstacle is timed against a different initial pose's straight path; its candidates go
    # round the poses not yet taken, in a random order.
    free_poses = [int(k) for k in rng.permutation(len(starts_xy))]
    for size_class, count in spec.counts:
        for _ in range(count):
            best, best_score, best_pose = None, -1, None
            for c in range(CANDIDATES):
                k = free_poses[c % len(free_poses)]
                m = candidate(size_class, spec, rng, k, starts_xy, goal_xy, layout, placed)
                if m is None or not _clear_geometry(m, layout, placed) or not _clear_of_parked_robot((m,), layout):
                    continue
                score = corridors_blocked(m.swept() if m.repeat else m.at(m.period), layout)
                if score > best_score:
                    best, best_score, best_pose = m, score, k
            if best is None:
                return None
            placed.append(best)
            free_poses.remove(best_pose)
    return tuple(placed)


def _place_static_clutter(counts, rng, layout: Layout, moving: tuple[MovingObstacle, ...]):
    """Env3's static clutter (layout_generation's placement rules and robot clearance), every obstacle also
    OBSTACLE_GAP clear of the moving obstacles' swept volumes; None if it does not fit."""
    goal_tcp = np.asarray(layout.goal_pose[:3])
    start_tcps = np.array([p.tcp_pose[:3] for p in layout.initial_poses])
    configurations = [layout.goal_qpos] + [p.qpos for p in layout.initial_poses]
    swept = [m.swept() for m in moving]

    def draw(size_class, others):
        for _ in range(200):
            candidate = _random_obstacle(size_class, rng, goal_tcp[:2], start_tcps)
            z = candidate.position[2]
            xy = np.array([[candidate.position[0], candidate.position[1], z]])
            if _clear_of(candidate, others, goal_tcp, start_tcps) and all(
                box.distance(xy)[0] >= candidate.footprint_radius + OBSTACLE_GAP for box in swept
            ):
                return candidate
        return None

    return place_obstacles(counts, draw, configurations)


def _draw_task(rng, free: PandaKinematics, scene: str, index: int, seed: int) -> Layout | None:
    """Goal and five initial poses as Env3 draws them (robot/tasks.py), no obstacles yet."""
    task = sample_task(rng, free)
    first = InitialPose(tuple(float(v) for v in task.start_q), tuple(float(v) for v in task.start_pose))
    starts = _draw_starts(first, rng, task.goal_pose, free, lambda tcp: True)
    if starts is None:
        return None
    goal = task.goal_pose
    return Layout(scene=scene, index=index, seed=seed, obstacles=(),
                  target_position=(float(goal[0]), float(goal[1]), float(goal[2])),
                  goal_pose=tuple(float(v) for v in goal), goal_qpos=tuple(float(v) for v in task.goal_q),
                  initial_poses=tuple(starts))


def generate_moving_layout(scene: str, index: int, split: str = "eval") -> Layout:
    """Layout `index` of a moving scene: a task, the moving obstacles, Env3's clutter around them, redrawn
    until every check passes (module docstring)."""
    return _generate(scene, index, split)[0]


def _generate(scene: str, index: int, split: str):
    """(layout, its five episodes' checks: `check_episodes`'s rows)."""
    spec, scene_spec = MOVING_SCENES[scene], SCENES[scene]
    static_spec = SCENES[spec.static_scene]
    split = layout_split(split)
    seed = LAYOUT_SPLITS[split] + 1000 * scene_spec.seed_group + index
    rng = np.random.default_rng(seed)
    free = PandaKinematics()
    for _ in range(MAX_ATTEMPTS):
        task = _draw_task(rng, free, scene, index, seed)
        if task is None:
            continue
        moving = _draw_moving(spec, task, rng)
        if moving is None or not _clear_of_parked_robot(moving, task):
            continue
        obstacles = _place_static_clutter(static_spec.counts, rng, task, moving)
        if obstacles is None:
            continue
        layout = dataclasses.replace(task, obstacles=obstacles, moving=moving)
        # The moving obstacles were drawn before the clutter: they keep clear of it by construction.
        check_moving_layout(layout)
        plans = []
        for k, pose in enumerate(layout.initial_poses):
            plans.append(plan_space_time(layout, pose.qpos, oracle_seed(layout, k)))
            if plans[-1] is None:
                break
        else:
            # The oracle's plans are checked in the model; they must also succeed when the env plays them.
            rows = check_episodes(scene, split, range(5 * index, 5 * index + 5), layout, plans)
            if all(row["oracle"] == "success" for row in rows):
                return layout, rows
    raise RuntimeError(f"generate_moving_layout: no valid layout for scene {scene!r} index {index} in "
                       f"{MAX_ATTEMPTS} draws")


# --- checks in the env --------------------------------------------------------------------------


def run_targets(env, seed: int, targets: np.ndarray | None) -> dict:
    """Plays episode `seed` with one target per control step (then the last held; None: the goal), as the
    waypoint planners' policies emit them; the episode's final info."""
    from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv  # noqa: F401  (the env type)

    env.reset(seed=seed)
    goal = np.asarray(env.layout.goal_pose)
    for step in range(env._max_episode_steps):
        target = goal if targets is None else targets[min(step, len(targets) - 1)]
        _, _, terminated, truncated, info = env.step(target)
        if terminated or truncated:
            return info
    return info


def _swept_outcome(layout: Layout, split: str, episode: int, targets) -> str:
    """`targets` played in `layout` with each moving obstacle replaced by its swept volume, standing still:
    a collision there means the plan meets a place a moving obstacle ever is (geometry), so whether it
    collides in the moving scene is a matter of timing."""
    import lerobot_cape.envs.panda_clutter_env as panda_clutter_env

    static = dataclasses.replace(layout, obstacles=tuple(layout.obstacles) + tuple(m.swept() for m in layout.moving),
                                 moving=())
    shipped = panda_clutter_env.get_layout
    panda_clutter_env.get_layout = lambda *args, **kwargs: static
    env = panda_clutter_env.PandaClutterEnv(MOVING_SCENES[layout.scene].static_scene, "full", layout_split=split)
    try:
        return run_targets(env, episode, targets)["outcome"]
    finally:
        env.close()
        panda_clutter_env.get_layout = shipped


def check_episodes(scene: str, split: str, episodes: range = range(N_EPISODES), layout: Layout | None = None,
                   plans: list | None = None, swept: bool = False) -> list[dict]:
    """Per episode: the oracle's outcome, and OMPL (true geometry)'s planned once on the obstacles' t = 0
    positions and executed without re-planning (the difficulty check); with `swept`, also that plan
    against the moving obstacles' swept volumes (`_swept_outcome`, the geometry-or-timing diagnosis).
    `layout` (with its oracle `plans` per initial pose): play that layout instead of the shipped one (while
    generating)."""
    import lerobot_cape.envs.panda_clutter_env as panda_clutter_env
    from lerobot_cape.evaluation.classical import true_geometry_waypoints

    shipped = panda_clutter_env.get_layout
    if layout is not None:
        panda_clutter_env.get_layout = lambda *args, **kwargs: layout
    env = panda_clutter_env.PandaClutterEnv(scene, "full", layout_split=split)
    rows = []
    try:
        for episode in episodes:
            env.reset(seed=episode)
            layout, pose = env.layout, episode % 5
            q_start = layout.initial_poses[pose].qpos
            started = time.perf_counter()
            plan = plans[pose] if plans is not None else plan_space_time(layout, q_start, oracle_seed(layout, pose))
            oracle_s = time.perf_counter() - started
            oracle = run_targets(env, episode, None if plan is None else plan.targets)
            naive_targets = true_geometry_waypoints(layout, q_start, seed=oracle_seed(layout, pose) + 7)
            naive = run_targets(env, episode, naive_targets)
            rows.append({
                "scene": scene, "split": split, "episode": episode,
                "oracle": oracle["outcome"], "oracle_steps": None if plan is None else plan.arrival_step + 1,
                "oracle_plan_s": round(oracle_s, 3), "oracle_candidate": None if plan is None else plan.candidate,
                "naive": naive["outcome"], "naive_planned": naive_targets is not None,
            })
            if swept:
                rows[-1]["naive_swept"] = _swept_outcome(layout, split, episode, naive_targets)
    finally:
        env.close()
        panda_clutter_env.get_layout = shipped
    return rows


# --- CLI ----------------------------------------------------------------------------------------


def _generate_job(job):
    """Generates one layout and replays its five episodes; both kept under `partial` (a rerun resumes)."""
    scene, split, index, partial = job
    done = partial / split / scene / f"{index:02d}.json"
    if done.exists():
        saved = json.loads(done.read_text())
        return scene, split, index, Layout.from_json(saved["layout"]), saved["rows"], 0.0
    started = time.perf_counter()
    layout, rows = _generate(scene, index, split)
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps({"layout": layout.to_json(), "rows": rows}))
    return scene, split, index, layout, rows, time.perf_counter() - started


def _check_job(job):
    scene, split, first = job
    return check_episodes(scene, split, range(first, first + 5), swept=True)


def main(argv: list[str] | None = None) -> None:
    """Writes the moving scenes' layouts (or, with --check, replays them and prints the counts)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--scenes", nargs="+", default=list(MOVING_SCENE_NAMES), choices=MOVING_SCENE_NAMES)
    parser.add_argument("--splits", nargs="+", default=list(LAYOUT_SPLITS), choices=list(LAYOUT_SPLITS))
    parser.add_argument("--out", type=Path, default=None, help="write under this folder, not layout_data/")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--check", type=Path, default=None,
                        help="replay the shipped layouts' episodes, write one JSON line each to this file")
    parser.add_argument("--partial", type=Path, default=Path("outputs/moving_layouts"),
                        help="each generated layout and its episodes' checks, kept here so a rerun resumes")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs: expected a positive int, got {args.jobs}")
    started = time.perf_counter()
    context = mp.get_context("spawn")
    if args.check is not None:
        jobs = [(s, sp, 5 * i) for s in args.scenes for sp in args.splits for i in range(N_LAYOUTS)]
        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool, args.check.open("w") as out:
            for rows in pool.map(_check_job, jobs):
                for row in rows:
                    out.write(json.dumps(row) + "\n")
                out.flush()
        print(f"[moving-layouts] checked {len(jobs) * 5} episodes in {time.perf_counter() - started:.0f} s")
        return
    # The eval split first, both scenes, then validation.
    jobs = [(s, sp, i, args.partial) for sp in args.splits for s in args.scenes for i in range(N_LAYOUTS)]
    results: dict = {}
    failed = []
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context) as pool:
        futures = {pool.submit(_generate_job, job): job for job in jobs}
        # As they finish: a layout that finds no valid draw is reported and the others go on (each is kept
        # under --partial, so a rerun redoes only what is missing).
        for future in as_completed(futures):
            try:
                scene, split, index, layout, rows, seconds = future.result()
            except RuntimeError as error:
                failed.append(futures[future][:3])
                print(f"[moving-layouts] {error}", flush=True)
                continue
            results.setdefault((scene, split), {})[index] = layout
            outcomes = " ".join(f"{r['oracle']}/{r['naive']}" for r in rows)
            print(f"[moving-layouts] {split} {scene} {index:2d} in {seconds:.1f} s; oracle/naive: {outcomes}",
                  flush=True)
            if len(results[(scene, split)]) == N_LAYOUTS:
                path = write_layouts(scene, split, [results[(scene, split)][i] for i in range(N_LAYOUTS)], args.out)
                print(f"[moving-layouts] wrote {path}", flush=True)
    if failed:
        raise SystemExit(f"[moving-layouts] no valid layout for {failed}; nothing written for their scenes")
    print(f"[moving-layouts] {len(jobs)} layouts in {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
