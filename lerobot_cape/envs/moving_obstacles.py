"""Moving obstacles: kinematic solids on straight lines, their position a pure function of simulated time.

A `MovingObstacle` is a box or cylinder (MuJoCo's size convention, as `scenes.Obstacle`) whose centre
slides on the segment `path_start` -> `path_end` at `speed`:

- `repeat=True` (the `crossing` scene): back and forth for ever, a triangle wave of period
  2 |path_end - path_start| / speed; `phase` (s) shifts the clock, so at t = 0 it is `phase` seconds
  into its motion from `path_start`;
- `repeat=False` (the `late` scene): at rest at `path_start` until `delay` (s), then once to `path_end`
  at `speed`, and at rest there.

The yaw never changes, so an obstacle's swept volume is a box along its line (`swept`). In MuJoCo each
moving obstacle is a mocap body (`moving_obstacles_xml`): the arm cannot push it, and contacts with it
count as with any obstacle; `MovingObstacleDriver` sets the mocap positions from `data.time` before
every physics step. Layouts carry them in `Layout.moving`, written to layout_data/ with the rest of
the layout; `check_moving_layout` refuses a hand-written one whose speed is outside the scene's range
or whose path runs through a start or the goal keep-out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from lerobot_cape.envs.scenes import BOX, CYLINDER, MEDIUM, SMALL, Layout, Obstacle, SizeClass

# The wrist regime's accumulated cloud in the moving scenes forgets a voxel not seen again for this long
# (s): a moving obstacle leaves a trail of at most speed x this behind it, and a static obstacle out of
# the camera's view for longer is forgotten too (lerobot_cape.perception.TimedVoxelCloud).
MOVING_VOXEL_MAX_AGE = 1.0
MOVING_RGBA = "0.3 0.75 0.4 1"  # green: the moving obstacles stand out in the pictures and videos
MOVING_BODY_PREFIX = "moving_obstacle_"


@dataclass(frozen=True)
class MovingSceneSpec:
    """What a moving scene adds to Env3's layout (the same split and index)."""

    name: str
    static_scene: str  # whose shipped layouts give the static clutter, goal and initial poses
    counts: tuple[tuple[SizeClass, int], ...]  # the moving obstacles' size classes
    speed_range: tuple[float, float]  # m/s
    repeat: bool  # back and forth for ever (crossing), or once after a delay (late)
    delay_range: tuple[float, float] = (0.0, 0.0)  # s at rest before moving (late)
    height_range: tuple[float, float] = (0.0, 0.0)  # m, full height of every moving obstacle


# Moving obstacles have the small and medium classes' footprints but stand taller than the hand can pass
# over: the TCP rises at most MAX_TCP_HEIGHT (0.3 m) above the table and the fingertips reach about 0.01 m
# below it, so over a top at 0.28 m or more no plan keeps the 0.02 m planning margin; it must go round or
# wait. At the size classes' own heights (at most 0.24 m) a plan simply flew over where a moving obstacle
# stood at t = 0, and so over its whole lane (docs/benchmark.md, "Moving obstacles": why the heights).
MOVING_HEIGHT = (0.28, 0.36)

MOVING_SCENES: dict[str, MovingSceneSpec] = {
    # An unhurried hand or a conveyor belt: a medium and a small obstacle across the corridors (a third
    # rarely finds a lane clear of the first two's swept volumes).
    "crossing": MovingSceneSpec("crossing", "medium", ((MEDIUM, 1), (SMALL, 1)), (0.1, 0.3), True,
                                height_range=MOVING_HEIGHT),
    # One medium obstacle standing beside every straight start-goal path at t = 0 that slides into the
    # corridor after the first plan (from 0.5 - 1.0 s) and stops there.
    "late": MovingSceneSpec("late", "medium", ((MEDIUM, 1),), (0.1, 0.3), False, (0.5, 1.0),
                            height_range=MOVING_HEIGHT),
}


def _unit(vector) -> np.ndarray:
    vector = np.asarray(vector, dtype=np.float64)
    return vector / np.linalg.norm(vector)


@dataclass(frozen=True)
class MovingObstacle:
    """A kinematic obstacle on a straight line (see the module docstring for the motion)."""

    kind: str  # BOX or CYLINDER
    size: tuple[float, ...]  # box: 3 half-extents; cylinder: (radius, half height)
    yaw: float  # rad about the world z axis, constant
    path_start: tuple[float, float, float]  # centre positions, z = half height (it stands on the table)
    path_end: tuple[float, float, float]
    speed: float  # m/s
    phase: float = 0.0  # s into the motion at t = 0 (repeat only)
    delay: float = 0.0  # s at rest at path_start before moving (once only)
    repeat: bool = True

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.subtract(self.path_end, self.path_start)))

    @property
    def period(self) -> float:
        """s for one full motion: there and back (repeat), or the delay plus the way (once)."""
        travel = self.length / self.speed
        return 2.0 * travel if self.repeat else self.delay + travel

    def distance_travelled(self, t) -> np.ndarray:
        """How far (m) along the line the centre is at simulated time(s) t."""
        t = np.asarray(t, dtype=np.float64)
        length = self.length
        if self.repeat:
            u = np.mod(self.speed * (t + self.phase), 2.0 * length)
            return length - np.abs(u - length)
        return np.clip(self.speed * (t - self.delay), 0.0, length)

    def position(self, t) -> np.ndarray:
        """Centre(s) at simulated time(s) t: (3,) for a scalar t, (T, 3) for T times."""
        start, end = np.asarray(self.path_start), np.asarray(self.path_end)
        along = self.distance_travelled(t)
        return start + np.multiply.outer(along / self.length, end - start)

    def at(self, t: float) -> Obstacle:
        """The static obstacle it is at time t."""
        return Obstacle(self.kind, tuple(float(v) for v in self.position(t)), self.size, self.yaw)

    def _extents(self) -> tuple[float, float]:
        """Half extents of the footprint along and across the line."""
        if self.kind == CYLINDER:
            return self.size[0], self.size[0]
        direction = np.subtract(self.path_end, self.path_start)
        angle = self.yaw - np.arctan2(direction[1], direction[0])
        c, s = abs(np.cos(angle)), abs(np.sin(angle))
        hx, hy = self.size[0], self.size[1]
        return hx * c + hy * s, hx * s + hy * c

    def swept(self, margin: float = 0.0) -> Obstacle:
        """A box that holds the obstacle at every time (grown by `margin` sideways and upwards)."""
        start, end = np.asarray(self.path_start), np.asarray(self.path_end)
        direction = end - start
        along, across = self._extents()
        half_height = self.size[-1] + margin / 2
        centre = (start + end) / 2
        return Obstacle(
            BOX,
            (float(centre[0]), float(centre[1]), float(half_height)),
            (self.length / 2 + along + margin, across + margin, float(half_height)),
            float(np.arctan2(direction[1], direction[0])),
        )

    def inflated(self, margin: float) -> MovingObstacle:
        """Grown by `margin` sideways and upwards (still on the table), as `layouts.inflated` grows obstacles."""
        size = tuple(s + margin for s in self.size[:-1]) + (self.size[-1] + margin / 2,)
        lift = size[-1] - self.size[-1]
        start = (self.path_start[0], self.path_start[1], self.path_start[2] + lift)
        end = (self.path_end[0], self.path_end[1], self.path_end[2] + lift)
        return MovingObstacle(self.kind, size, self.yaw, start, end, self.speed, self.phase, self.delay,
                              self.repeat)

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> MovingObstacle:
        return cls(
            kind=data["kind"],
            size=tuple(float(v) for v in data["size"]),
            yaw=float(data["yaw"]),
            path_start=tuple(float(v) for v in data["path_start"]),
            path_end=tuple(float(v) for v in data["path_end"]),
            speed=float(data["speed"]),
            phase=float(data.get("phase", 0.0)),
            delay=float(data.get("delay", 0.0)),
            repeat=bool(data.get("repeat", True)),
        )

    def describe(self) -> str:
        motion = "back and forth" if self.repeat else f"once after {self.delay:.2f} s"
        return (
            f"{self.kind:8s} size {np.round(self.size, 3).tolist()} from "
            f"{np.round(self.path_start[:2], 3).tolist()} to {np.round(self.path_end[:2], 3).tolist()} "
            f"at {self.speed:.3f} m/s, {motion}"
        )


def check_moving_layout(layout: Layout) -> None:
    """Refuses a moving scene's layout whose motion breaks the scene's rules (ValueError naming the field).

    Checked: shapes and sizes, a speed within the scene's range, a motion of the scene's kind, and a
    swept volume at least START_KEEP_OUT from every start TCP and GOAL_KEEP_OUT from the goal TCP (a
    path through a start pose or onto the target). The robot-clearance and oracle checks need the
    robot model and OMPL and are the generator's (moving_layouts.py)."""
    # Imported here: layout_generation imports the MJCF builder, which imports this module.
    from lerobot_cape.envs.layout_generation import GOAL_KEEP_OUT, START_KEEP_OUT

    spec = MOVING_SCENES.get(layout.scene)
    if spec is None:
        raise ValueError(f"scene: expected one of {list(MOVING_SCENES)} for a layout with moving "
                         f"obstacles, got {layout.scene!r}")
    if not layout.moving:
        raise ValueError(f"moving: expected the moving obstacles of scene {layout.scene!r}, got none")
    starts = np.array([p.tcp_pose[:3] for p in layout.initial_poses]).reshape(-1, 3)
    goal = np.asarray(layout.goal_pose[:3])[None]
    low, high = spec.speed_range
    for j, m in enumerate(layout.moving):
        where = f"moving[{j}]"
        if m.kind not in (BOX, CYLINDER) or len(m.size) != (3 if m.kind == BOX else 2):
            raise ValueError(f"{where}.kind/size: expected a box (3 half-extents) or a cylinder (radius, half "
                             f"height), got {m.kind!r} {m.size}")
        if not all(np.isfinite(m.size)) or min(m.size) <= 0:
            raise ValueError(f"{where}.size: expected positive sizes (m), got {m.size}")
        h_low, h_high = spec.height_range
        if not h_low - 1e-9 <= 2 * m.size[-1] <= h_high + 1e-9:
            raise ValueError(f"{where}.size: expected a full height in [{h_low}, {h_high}] m (scene "
                             f"{layout.scene}), got {2 * m.size[-1]:.3f}")
        if not (np.isfinite(m.speed) and low <= m.speed <= high):
            raise ValueError(f"{where}.speed: expected a speed in [{low}, {high}] m/s (scene {layout.scene}), "
                             f"got {m.speed}")
        if m.repeat != spec.repeat:
            raise ValueError(f"{where}.repeat: expected {spec.repeat} (scene {layout.scene}), got {m.repeat}")
        d_low, d_high = spec.delay_range
        if not d_low <= m.delay <= d_high:
            raise ValueError(f"{where}.delay: expected a delay in [{d_low}, {d_high}] s (scene {layout.scene}), "
                             f"got {m.delay}")
        for name in ("path_start", "path_end"):
            z = getattr(m, name)[2]
            if abs(z - m.size[-1]) > 1e-6:
                raise ValueError(f"{where}.{name}: expected z = the half height {m.size[-1]} (standing on the "
                                 f"table), got {z}")
        if not m.length > 1e-3:
            raise ValueError(f"{where}.path_end: expected a path longer than 1 mm, got {m.length:.4f} m")
        swept = m.swept()
        to_start = swept.distance(starts) if len(starts) else np.array([np.inf])
        if to_start.min() < START_KEEP_OUT:
            k = int(np.argmin(to_start))
            raise ValueError(
                f"{where}.path_start/path_end: expected a path at least {START_KEEP_OUT} m from every initial "
                f"TCP, got {to_start[k]:.3f} m from initial pose {k}")
        to_goal = float(swept.distance(goal)[0])
        if to_goal < GOAL_KEEP_OUT:
            raise ValueError(f"{where}.path_start/path_end: expected a path at least {GOAL_KEEP_OUT} m from the "
                             f"goal TCP, got {to_goal:.3f} m")


# --- MuJoCo ------------------------------------------------------------------------------------


def moving_obstacles_xml(layout: Layout) -> str:
    """One mocap body per moving obstacle, at its t = 0 position; its geom is an obstacle like the static
    ones (named obstacle_<index>, indices after the static obstacles')."""
    from lerobot_cape.robot.panda_model import OBSTACLE_GROUP, OBSTACLE_PREFIX

    parts = []
    for j, m in enumerate(layout.moving):
        pos = " ".join(f"{v:.6f}" for v in m.position(0.0))
        quat = " ".join(f"{v:.6f}" for v in m.at(0.0).quat())
        size = " ".join(f"{v:.6f}" for v in m.size)
        index = len(layout.obstacles) + j
        parts.append(
            f'<body name="{MOVING_BODY_PREFIX}{j}" mocap="true" pos="{pos}" quat="{quat}">'
            f'<geom name="{OBSTACLE_PREFIX}{index}" type="{m.kind}" size="{size}" group="{OBSTACLE_GROUP}" '
            f'contype="1" conaffinity="1" rgba="{MOVING_RGBA}"/></body>'
        )
    return "\n".join(parts)


class MovingObstacleDriver:
    """Moves a layout's mocap obstacles to where they are at `data.time`."""

    def __init__(self, model: mujoco.MjModel, layout: Layout):
        self.moving = layout.moving
        bodies = [model.body(f"{MOVING_BODY_PREFIX}{j}").id for j in range(len(self.moving))]
        self.mocap_ids = np.array([model.body_mocapid[b] for b in bodies], dtype=int)

    def positions(self, t: float) -> np.ndarray:
        return np.array([m.position(t) for m in self.moving]).reshape(-1, 3)

    def apply(self, data: mujoco.MjData) -> None:
        """Sets the mocap positions for `data.time` (call before mj_step / mj_forward)."""
        if len(self.mocap_ids):
            data.mocap_pos[self.mocap_ids] = self.positions(float(data.time))


class MovingSurfaceCloud:
    """The full regime's cloud with moving obstacles: P points area-weighted over every exposed surface,
    drawn once at reset like the static scenes', the moving obstacles' points carried with them."""

    def __init__(self, layout: Layout, n_points: int, rng: np.random.Generator):
        from lerobot_cape.envs.point_cloud import sample_surfaces_per_obstacle

        obstacles = tuple(layout.obstacles) + tuple(m.at(0.0) for m in layout.moving)
        clouds = sample_surfaces_per_obstacle(obstacles, n_points, rng)
        n_static = len(layout.obstacles)
        self._static = np.concatenate(clouds[:n_static] + [np.zeros((0, 3))])
        self._moving = layout.moving
        self._local = [cloud - m.position(0.0) for cloud, m in zip(clouds[n_static:], layout.moving, strict=True)]

    def points(self, t: float) -> np.ndarray:
        """(P, 3) world points at simulated time t."""
        moved = [local + m.position(t) for local, m in zip(self._local, self._moving, strict=True)]
        return np.concatenate([self._static, *moved])
