"""The benchmark's scenes as data: what obstacles a scene has, where they stand, which episode a seed picks.

Nothing here touches MuJoCo. A `Layout` (obstacles, target object, goal and the five initial robot
poses) is plain data that prints, compares and round-trips through JSON; `layouts.py` loads the
shipped layouts, `layout_generation.py` generates them with the robot model, `panda_clutter_env.py`
simulates them.

Obstacle sizes (metres; boxes give half-extents, cylinders radius and half-height, as MuJoCo does):

    class    footprint half-size / radius    height (full)     shapes
    small    0.015 - 0.035                   0.04 - 0.16       box, cylinder
    medium   0.05 - 0.07                     0.12 - 0.24       box, cylinder
    large    0.08 - 0.11                     0.16 - 0.26       box, cylinder
    pyramid  0.03 (apex), 0.025 (others)     0.26              cylinder (Env1, six in rows of 1, 2, 3)
    wall     0.04 along the path, 0.12 across 0.26             box (one wall across the straight path)

Small obstacles stand anywhere over the task region; medium and large ones across the middle of a
straight start-goal path (layout_generation.py).
Env1 "concept": D3IL's Avoiding pyramid (below) between the starts and the goal; Env2 "easy": 25 small;
Env3 "medium": 15 small + 2 medium; Env4 "hard": 25 small + 2 large (paper, Fig. 2). "wall", outside the
paper's table: one wall standing squarely on the straight start-goal segment of every initial pose
(Env1 before the pyramid, drawn from the same seeds).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field

import numpy as np

# Benchmark layouts are drawn from seeds at and above this base; training data uses seeds from 0 upward.
EVAL_SEED_BASE = 1_000_000
# Validation layouts (same scenes, other seeds) for choosing inference settings without touching the
# evaluation layouts: set CAPE_LAYOUT_SPLIT=validation.
VALIDATION_SEED_BASE = 3_000_000
LAYOUT_SPLITS = {"eval": EVAL_SEED_BASE, "validation": VALIDATION_SEED_BASE}
N_LAYOUTS = 20
N_INITIAL_POSES = 5
N_EPISODES = N_LAYOUTS * N_INITIAL_POSES


def layout_split(split: str | None = None) -> str:
    """The layout split to draw from: `split` when given (the env config's `layout_split`), else
    $CAPE_LAYOUT_SPLIT, else "eval" (the benchmark). An explicit split wins over the variable."""
    if split is not None:
        if split not in LAYOUT_SPLITS:
            raise ValueError(f"layout_split: expected one of {sorted(LAYOUT_SPLITS)}, got {split!r}")
        return split
    split = os.environ.get("CAPE_LAYOUT_SPLIT", "eval")
    if split not in LAYOUT_SPLITS:
        raise ValueError(f"CAPE_LAYOUT_SPLIT: expected one of {sorted(LAYOUT_SPLITS)}, got {split!r}")
    return split


SCENE_NAMES = ("concept", "easy", "medium", "hard", "wall")
# Scenes with moving obstacles (moving_obstacles.py): Env3's static clutter plus kinematic obstacles.
MOVING_SCENE_NAMES = ("crossing", "late")
REGIMES = ("full", "wrist")

BOX = "box"
CYLINDER = "cylinder"


@dataclass(frozen=True)
class SizeClass:
    """Ranges an obstacle of one class is drawn from (metres)."""

    name: str
    half_footprint: tuple[float, float]  # box half-extent in x and y / cylinder radius
    height: tuple[float, float]  # full height, the obstacle stands on the table


SMALL = SizeClass("small", (0.015, 0.035), (0.04, 0.16))
MEDIUM = SizeClass("medium", (0.05, 0.07), (0.12, 0.24))
LARGE = SizeClass("large", (0.08, 0.11), (0.16, 0.26))

# The wall scene: thin along the straight path, wide across it, low enough to pass over at the
# 0.3 m TCP height limit but tall enough that a straight obstacle-free path hits it.
WALL_HALF_SIZE = (0.04, 0.12, 0.13)

# Env1, D3IL's Avoiding task (Jia et al., ICLR 2024; gym_avoiding/envs/avoiding.py): rows of 1, 2 and 3
# cylinders from the start side to the goal, rows 0.18 m apart, each row's obstacles offset by
# 0.075 m and 2 x 0.075 m to either side of the axis, radius 0.03 m (row 1) and 0.025 m, sized for a
# thin rod whose tip is the only thing that must pass. Scaled for the Panda hand, frozen before any
# policy ran on it:
# - across the axis x 2.2 (offset 0.165 m): neighbours in a row stand 0.33 - 0.05 = 0.28 m apart
#   surface to surface = 2 (r + epsilon) of the policy's guarded TCP sphere (0.08 + 0.06 m), so a
#   guided plan has zero cost on the gap's midline and the 0.2 m wide hand keeps 0.04 m each side at
#   any yaw (twice the solvability check's 0.02 m margin);
# - along the axis x 1 (D3IL's 0.18 m): with the start 0.17 m before row 1 (0.14 m guarded sphere plus
#   the apex radius) and the goal 0.18 m behind row 3 (beyond GOAL_KEEP_OUT 0.15 m), the pyramid
#   needs 0.17 + 2 x 0.18 + 0.18 = 0.71 m of straight start-goal distance, and the task region
#   (0.4 x 0.8 m) has at most 0.89 m: the 2.2 scale along the axis too (1.14 m) cannot fit. So
#   the diagonal gaps between rows are 0.244 m centre to centre, 0.19 m free: routes that weave
#   between rows pass with the sphere's 0.16 m but not with its guarded 0.28 m;
# - radii as D3IL's (the gaps, not the pillars' thickness, make the routes); height 0.26 m as the
#   wall's, so passing over at the 0.3 m TCP limit leaves 0.04 m, inside the guarded sphere.
PYRAMID_ROW_SPACING = 0.18  # m, along the start-goal axis
PYRAMID_LATERAL_OFFSET = 0.165  # m, D3IL's 0.075 x 2.2
PYRAMID_APEX_RADIUS = 0.03
PYRAMID_RADIUS = 0.025
PYRAMID_HALF_HEIGHT = 0.13
PYRAMID_START_DISTANCE = 0.17  # m, at least, from a start TCP to row 1 along the axis
PYRAMID_GOAL_DISTANCE = 0.18  # m, from the goal TCP back to row 3 along the axis
# Straight start-goal distance (horizontal) the pyramid needs: 0.71 m.
PYRAMID_MIN_LENGTH = PYRAMID_START_DISTANCE + 2 * PYRAMID_ROW_SPACING + PYRAMID_GOAL_DISTANCE

CLUTTER, PYRAMID, WALL = "clutter", "pyramid", "wall"
CROSSING, LATE = "crossing", "late"  # Env3's clutter plus moving obstacles (moving_obstacles.py)


@dataclass(frozen=True)
class SceneSpec:
    """A scene: how its obstacles are made, and the seeds its layouts are drawn from."""

    name: str
    seed_group: int  # layout i is drawn from seed <split base> + 1000 * seed_group + i
    kind: str = CLUTTER  # CLUTTER (counts below), PYRAMID or WALL
    counts: tuple[tuple[SizeClass, int], ...] = ()


SCENES: dict[str, SceneSpec] = {
    # Env1-4 in the paper. The wall keeps seed group 1, Env1's before the pyramid replaced it.
    "concept": SceneSpec("concept", 5, PYRAMID),
    "easy": SceneSpec("easy", 2, counts=((SMALL, 25),)),
    "medium": SceneSpec("medium", 3, counts=((MEDIUM, 2), (SMALL, 15))),
    "hard": SceneSpec("hard", 4, counts=((LARGE, 2), (SMALL, 25))),
    "wall": SceneSpec("wall", 1, WALL),
    # Env3's layouts (the same split and index) plus moving obstacles drawn from these seed groups.
    "crossing": SceneSpec("crossing", 6, CROSSING, counts=((MEDIUM, 2), (SMALL, 15))),
    "late": SceneSpec("late", 7, LATE, counts=((MEDIUM, 2), (SMALL, 15))),
}


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle standing on the table; `size` follows MuJoCo's geom size convention."""

    kind: str  # BOX or CYLINDER
    position: tuple[float, float, float]  # centre, world frame; z = half height (it stands on z = 0)
    size: tuple[float, ...]  # box: 3 half-extents; cylinder: (radius, half height)
    yaw: float = 0.0  # rotation about the world z axis, radians

    @property
    def height(self) -> float:
        return 2.0 * self.size[-1]

    @property
    def footprint_radius(self) -> float:
        """Radius of the smallest vertical cylinder around the obstacle."""
        return float(np.hypot(*self.size[:2])) if self.kind == BOX else float(self.size[0])

    def rotation(self) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def quat(self) -> tuple[float, float, float, float]:
        """MuJoCo [w, x, y, z] for the yaw."""
        return (float(np.cos(self.yaw / 2)), 0.0, 0.0, float(np.sin(self.yaw / 2)))

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Exact Euclidean distance of (N, 3) world points to the solid (0 inside)."""
        local = (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation()
        if self.kind == BOX:
            outside = np.maximum(np.abs(local) - np.asarray(self.size), 0.0)
            return np.linalg.norm(outside, axis=-1)
        radius, half_height = self.size
        radial = np.maximum(np.hypot(local[:, 0], local[:, 1]) - radius, 0.0)
        vertical = np.maximum(np.abs(local[:, 2]) - half_height, 0.0)
        return np.hypot(radial, vertical)

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance of (N, 3) world points to the obstacle's surface (0 on it)."""
        local = (np.asarray(points, dtype=np.float64) - self.position) @ self.rotation()
        if self.kind == BOX:
            q = np.abs(local) - np.asarray(self.size)
            outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
            inside = np.minimum(q.max(axis=-1), 0.0)
            return np.abs(outside + inside)
        radius, half_height = self.size
        q = np.stack([np.hypot(local[:, 0], local[:, 1]) - radius, np.abs(local[:, 2]) - half_height], -1)
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return np.abs(outside + inside)


@dataclass(frozen=True)
class InitialPose:
    """One initial robot state of a layout: joint positions and the TCP pose they give."""

    qpos: tuple[float, ...]  # 7 arm joints, radians
    tcp_pose: tuple[float, ...]  # 9-D


@dataclass(frozen=True)
class Layout:
    """One benchmark layout: obstacles, the target object, the goal TCP pose and five initial poses."""

    scene: str
    index: int  # 0 .. N_LAYOUTS - 1
    seed: int  # the seed it was drawn from (EVAL_SEED_BASE + ...), resampling attempts included
    obstacles: tuple[Obstacle, ...]
    target_position: tuple[float, float, float]  # grasp point on the target object (not an obstacle)
    goal_pose: tuple[float, ...]  # 9-D TCP pose that reaches (grasps) the target object
    goal_qpos: tuple[float, ...]  # a joint solution of goal_pose, used by the solvability check
    initial_poses: tuple[InitialPose, ...] = field(default_factory=tuple)
    # Kinematic obstacles moved as a function of simulated time (moving_obstacles.MovingObstacle);
    # empty for the static scenes, whose JSON leaves the key out.
    moving: tuple = ()

    def to_json(self) -> dict:
        data = asdict(self)
        if not self.moving:
            del data["moving"]
        return data

    @classmethod
    def from_json(cls, data: dict) -> Layout:
        return cls(
            scene=data["scene"],
            index=int(data["index"]),
            seed=int(data["seed"]),
            obstacles=tuple(
                Obstacle(o["kind"], tuple(o["position"]), tuple(o["size"]), float(o["yaw"]))
                for o in data["obstacles"]
            ),
            target_position=tuple(data["target_position"]),
            goal_pose=tuple(data["goal_pose"]),
            goal_qpos=tuple(data["goal_qpos"]),
            initial_poses=tuple(
                InitialPose(tuple(p["qpos"]), tuple(p["tcp_pose"])) for p in data["initial_poses"]
            ),
            moving=_moving_from_json(data.get("moving", ())),
        )

    def describe(self) -> str:
        """A human-readable summary (`print(layout.describe())`)."""
        lines = [
            f"scene {self.scene} layout {self.index} (seed {self.seed}): {len(self.obstacles)} obstacles",
            f"  target object at {np.round(self.target_position, 3).tolist()}, "
            f"goal TCP {np.round(self.goal_pose[:3], 3).tolist()}",
        ]
        for i, pose in enumerate(self.initial_poses):
            lines.append(f"  initial pose {i}: TCP {np.round(pose.tcp_pose[:3], 3).tolist()}")
        for o in self.obstacles:
            lines.append(
                f"  {o.kind:8s} at {np.round(o.position, 3).tolist()} size {np.round(o.size, 3).tolist()} "
                f"yaw {o.yaw:.2f}"
            )
        lines.extend(f"  moving {m.describe()}" for m in self.moving)
        return "\n".join(lines)

    def dumps(self) -> str:
        return json.dumps(self.to_json())


def _moving_from_json(items) -> tuple:
    if not items:
        return ()
    # Imported here: moving_obstacles imports this module.
    from lerobot_cape.envs.moving_obstacles import MovingObstacle

    return tuple(MovingObstacle.from_json(item) for item in items)


def benchmark_episode(seed: int) -> tuple[int, int]:
    """`reset(seed=k)` plays benchmark episode k % 100: layout (k // 5) % 20, initial pose k % 5.

    `lerobot-eval` seeds episode i with start_seed + i, so `--seed=0 --eval.n_episodes=100` (or any
    multiple of 100 as start seed) covers every layout and initial pose exactly once.
    """
    if seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed}")
    episode = seed % N_EPISODES
    return episode // N_INITIAL_POSES, episode % N_INITIAL_POSES


def parse_task(task: str) -> tuple[str, str]:
    """'medium_wrist' -> ('medium', 'wrist')."""
    scene, _, regime = str(task).partition("_")
    if scene not in SCENES or regime not in REGIMES:
        valid = [f"{s}_{r}" for r in REGIMES for s in SCENE_NAMES + MOVING_SCENE_NAMES]
        raise ValueError(f"task: expected one of {valid}, got {task!r}")
    return scene, regime
