"""MJCF for one layout: the robot developer's Panda scene plus the obstacles, the target object and a scene camera."""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.envs.moving_obstacles import moving_obstacles_xml
from lerobot_cape.envs.scenes import BOX, Layout, Obstacle
from lerobot_cape.robot.panda_model import OBSTACLE_GROUP, OBSTACLE_PREFIX, panda_scene_xml

# The target object is not an obstacle: no contacts, and a geom group that neither the wrist depth
# camera nor the obstacle point cloud sees. Only `render()` shows it.
TARGET_GROUP = 4
TARGET_NAME = "target_object"
# A 4 x 4 cm post standing on the table, its top 2 cm above the grasp point (the goal TCP position).
TARGET_HALF_FOOTPRINT = 0.02
TARGET_TOP_ABOVE_GRASP = 0.02
SCENE_CAMERA = "scene_camera"
OBSTACLE_RGBA = ("0.35 0.55 0.85 1", "0.85 0.65 0.3 1")  # boxes, cylinders

# Looks at the task region from the front-right and above, so the robot and the clutter both show.
SCENE_CAMERA_POS = (1.3, -0.95, 1.0)
SCENE_CAMERA_LOOKAT = (0.38, 0.0, 0.18)


def _look_at_xyaxes(pos, lookat) -> str:
    """MuJoCo camera axes (right, up) for a camera at `pos` looking at `lookat` with world z up."""
    forward = np.asarray(lookat, dtype=float) - np.asarray(pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.6f}" for v in (*right, *up))


def scene_camera_xml() -> str:
    pos = " ".join(f"{v:.6f}" for v in SCENE_CAMERA_POS)
    xyaxes = _look_at_xyaxes(SCENE_CAMERA_POS, SCENE_CAMERA_LOOKAT)
    return f'<camera name="{SCENE_CAMERA}" pos="{pos}" xyaxes="{xyaxes}" fovy="50"/>'


def obstacle_xml(index: int, obstacle: Obstacle) -> str:
    pos = " ".join(f"{v:.6f}" for v in obstacle.position)
    size = " ".join(f"{v:.6f}" for v in obstacle.size)
    quat = " ".join(f"{v:.6f}" for v in obstacle.quat())
    rgba = OBSTACLE_RGBA[0] if obstacle.kind == BOX else OBSTACLE_RGBA[1]
    return (
        f'<geom name="{OBSTACLE_PREFIX}{index}" type="{obstacle.kind}" pos="{pos}" size="{size}" quat="{quat}" '
        f'group="{OBSTACLE_GROUP}" contype="1" conaffinity="1" rgba="{rgba}"/>'
    )


def target_xml(grasp_point) -> str:
    half_height = (grasp_point[2] + TARGET_TOP_ABOVE_GRASP) / 2
    pos = f"{grasp_point[0]:.6f} {grasp_point[1]:.6f} {half_height:.6f}"
    size = f"{TARGET_HALF_FOOTPRINT:.6f} {TARGET_HALF_FOOTPRINT:.6f} {half_height:.6f}"
    return (
        f'<geom name="{TARGET_NAME}" type="box" pos="{pos}" size="{size}" group="{TARGET_GROUP}" '
        f'contype="0" conaffinity="0" rgba="0.9 0.15 0.15 1"/>'
    )


def layout_xml(layout: Layout, visual_meshes: bool = False) -> str:
    parts = [scene_camera_xml(), *(obstacle_xml(i, o) for i, o in enumerate(layout.obstacles))]
    if layout.moving:
        parts.append(moving_obstacles_xml(layout))
    parts.append(target_xml(layout.target_position))
    return panda_scene_xml(extra_worldbody="\n".join(parts), visual_meshes=visual_meshes)


def obstacles_model(obstacles: tuple[Obstacle, ...]) -> mujoco.MjModel:
    """The robot among `obstacles` alone, for clearance checks while a layout is being drawn."""
    return mujoco.MjModel.from_xml_string(
        panda_scene_xml(
            extra_worldbody="\n".join(obstacle_xml(i, o) for i, o in enumerate(obstacles)),
            visual_meshes=False,
        )
    )


def build_model(
    layout: Layout, render_size: tuple[int, int] = (480, 640), visual_meshes: bool = False
) -> mujoco.MjModel:
    """Compiled model of the layout; the offscreen buffer is sized for `render_size` (height, width).

    `visual_meshes=True` for a model that is rendered: Franka's detailed meshes instead of the
    collision hulls in the visual group (physics and collisions are the same). They cost compile
    time: 0.4-0.9 s against about 20 ms without (shared 2-core machine, under load).
    """
    model = mujoco.MjModel.from_xml_string(layout_xml(layout, visual_meshes))
    model.vis.global_.offheight = max(model.vis.global_.offheight, render_size[0])
    model.vis.global_.offwidth = max(model.vis.global_.offwidth, render_size[1])
    # MSAA off: it multiplies the cost of an offscreen frame and videos do not need it.
    model.vis.quality.offsamples = 0
    return model
