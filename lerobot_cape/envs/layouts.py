"""The benchmark's layouts, shipped as JSON package data: what the env reads at reset.

`get_layout(scene, index, split)` reads layout `index` of `scene` from
`lerobot_cape/envs/layout_data/<split>/<scene>.json`: no OMPL, no generation, so a new OMPL or MuJoCo
release cannot change the benchmark under anyone. `cape-make-layouts` (layout_generation.py) draws and
writes those files; every shipped layout keeps PLANNING_MARGIN of clearance on a joint path from each
initial pose to the goal (the generator's solvability check).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from importlib import resources
from pathlib import Path

from lerobot_cape.envs.scenes import (
    MOVING_SCENE_NAMES,
    N_LAYOUTS,
    SCENES,
    Layout,
    Obstacle,
    SceneSpec,
    layout_split,
)

PLANNING_MARGIN = 0.02  # m, clearance the solvability check's path keeps from every obstacle

LAYOUT_DATA = "layout_data"  # the package-data folder, beside this module
FORMAT_VERSION = 1


def inflated(layout: Layout, margin: float = PLANNING_MARGIN) -> Layout:
    """The layout with every obstacle grown by `margin` sideways and upwards (still on the table).

    A robot configuration that does not touch the inflated obstacles keeps at least `margin` from
    the real ones (a grown box contains the box's Minkowski sum with a ball).
    """
    grown = []
    for o in layout.obstacles:
        size = tuple(s + margin for s in o.size[:-1]) + (o.size[-1] + margin / 2,)
        grown.append(Obstacle(o.kind, (o.position[0], o.position[1], size[-1]), size, o.yaw))
    moving = tuple(m.inflated(margin) for m in layout.moving)
    return dataclasses.replace(layout, obstacles=tuple(grown), moving=moving)


def _scene_spec(scene: str) -> SceneSpec:
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {list(SCENES)}, got {scene!r}")
    return SCENES[scene]


def layout_file(scene: str, split: str, root: Path | None = None) -> Path:
    """Where the layouts of `scene` in `split` are shipped (or written to, under `root`)."""
    base = Path(root) if root is not None else Path(str(resources.files("lerobot_cape.envs") / LAYOUT_DATA))
    return base / split / f"{scene}.json"


@functools.cache
def load_layouts(scene: str, split: str) -> tuple[Layout, ...]:
    """All N_LAYOUTS shipped layouts of `scene` in `split`, read once per process."""
    _scene_spec(scene)
    path = layout_file(scene, layout_split(split))
    if not path.exists():
        raise FileNotFoundError(
            f"{path}: no shipped layouts for scene {scene!r}, split {split!r}; run cape-make-layouts"
        )
    data = json.loads(path.read_text())
    if data.get("format") != FORMAT_VERSION or data.get("scene") != scene or data.get("split") != split:
        raise ValueError(
            f"{path}: expected format {FORMAT_VERSION} layouts of scene {scene!r}, split {split!r}, "
            f"got format "
            f"{data.get('format')!r}, scene {data.get('scene')!r}, split {data.get('split')!r}"
        )
    layouts = tuple(Layout.from_json(item) for item in data["layouts"])
    if scene in MOVING_SCENE_NAMES:
        from lerobot_cape.envs.moving_obstacles import check_moving_layout

        for layout in layouts:
            check_moving_layout(layout)
    if [layout.index for layout in layouts] != list(range(N_LAYOUTS)):
        raise ValueError(
            f"{path}: expected layouts 0..{N_LAYOUTS - 1} in order, got {[x.index for x in layouts]}"
        )
    return layouts


def get_layout(scene: str, index: int, split: str | None = None) -> Layout:
    """Shipped layout `index` (0..19) of `scene`; `split` as `layout_split` resolves it (None:
    $CAPE_LAYOUT_SPLIT, else "eval")."""
    if not 0 <= index < N_LAYOUTS:
        raise ValueError(f"index: expected a layout index in [0, {N_LAYOUTS}), got {index}")
    return load_layouts(scene, layout_split(split))[index]
