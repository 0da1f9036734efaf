"""Offscreen cameras: the wrist depth camera that builds the limited-regime cloud, and the video camera.

Both render through MuJoCo's `Renderer` (EGL when MUJOCO_GL=egl) and are created on first use, so a
full-regime environment that is never rendered opens no GL context.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.envs.mjcf import SCENE_CAMERA, TARGET_GROUP
from lerobot_cape.perception import DepthCamera, DepthPointCloud, mujoco_camera_pose, mujoco_depth_camera
from lerobot_cape.robot.panda_model import (
    OBSTACLE_GROUP,
    ROBOT_COLLISION_GROUP,
    ROBOT_VISUAL_GROUP,
    TABLE_GROUP,
)

WRIST_CAMERA = "wrist_camera"


def _visible(*groups: int, sites: bool) -> mujoco.MjvOption:
    """Scene options drawing only these geom groups (and the sites' default groups when `sites`)."""
    option = mujoco.MjvOption()
    option.geomgroup[:] = 0
    for group in groups:
        option.geomgroup[group] = 1
    if not sites:
        option.sitegroup[:] = 0
    return option


class _OffscreenCamera:
    """A MuJoCo `Renderer` of one size, opened on first use and closed with the camera."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, option: mujoco.MjvOption, depth: bool):
        self.model, self.height, self.width, self.option = model, height, width, option
        self._depth = depth
        self._renderer: mujoco.Renderer | None = None

    def _render(self, data: mujoco.MjData, camera) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            if self._depth:
                self._renderer.enable_depth_rendering()
        self._renderer.update_scene(data, camera=camera, scene_option=self.option)
        if not self._depth:
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class WristDepthCamera(_OffscreenCamera):
    """Depth images of the obstacles alone, back-projected to world points.

    Only the obstacle geom group is drawn, so the robot, the table and the target object never
    enter the cloud: what is hidden behind them stays unseen, as with a real camera whose robot
    and table points were segmented out.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_depth: float):
        super().__init__(model, height, width, _visible(OBSTACLE_GROUP, sites=True), depth=True)
        self.max_depth = max_depth
        self.camera_id = model.camera(WRIST_CAMERA).id
        self.fovy = float(model.cam_fovy[self.camera_id])
        # Built once: the ray grid of the camera's intrinsics is the same at every step.
        self._cloud = DepthPointCloud([mujoco_depth_camera(model, WRIST_CAMERA, height, width, max_depth)],
                                      table_plane=None)

    def world_points(self, data: mujoco.MjData) -> np.ndarray:
        depth = self._render(data, self.camera_id)
        return self._cloud.frame_points(WRIST_CAMERA, depth, world_from_camera=mujoco_camera_pose(data, self.camera_id))


class SceneDepthCamera(_OffscreenCamera):
    """Depth images of everything a real depth camera would see (table, obstacles, robot, target object; no
    sites), for `lerobot_cape.perception` to segment as it would a real camera's frames.

    The robot is drawn as its collision hulls (the geoms the robot filter removes), not Franka's detailed
    visual meshes, whether or not the model has them: their back-projected points lie within 0.01 mm of
    the hulls (the visual meshes' within 0.6 mm, 52 mm inside), so the filter's margin can be 1 mm, and a
    96 x 96 wrist view costs the same with visual meshes loaded (render + cloud 2.2 vs 1.7 ms, load 9).
    """

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int, max_depth: float):
        option = _visible(TABLE_GROUP, OBSTACLE_GROUP, ROBOT_COLLISION_GROUP, TARGET_GROUP, sites=False)
        super().__init__(model, height, width, option, depth=True)
        self.camera_id = model.camera(camera).id
        self.spec: DepthCamera = mujoco_depth_camera(model, camera, height, width, max_depth)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """(height, width) float32 z-depth in metres (the far plane where nothing is hit)."""
        return self._render(data, self.camera_id)

    def pose(self, data: mujoco.MjData) -> np.ndarray:
        return mujoco_camera_pose(data, self.camera_id)


class SceneCamera(_OffscreenCamera):
    """RGB frames of the whole scene for videos: shadows and MSAA off (the model sets offsamples=0)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        option = _visible(TABLE_GROUP, OBSTACLE_GROUP, ROBOT_VISUAL_GROUP, TARGET_GROUP, sites=False)
        super().__init__(model, height, width, option, depth=False)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        return self._render(data, SCENE_CAMERA)
