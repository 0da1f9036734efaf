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


class WristDepthCamera:
    """Depth images of the obstacles alone, back-projected to world points.

    Only the obstacle geom group is drawn, so the robot, the table and the target object never
    enter the cloud: what is hidden behind them stays unseen, as with a real camera whose robot
    and table points were segmented out.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_depth: float):
        self.model = model
        self.height, self.width, self.max_depth = height, width, max_depth
        self.camera_id = model.camera(WRIST_CAMERA).id
        self.fovy = float(model.cam_fovy[self.camera_id])
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        self.option.geomgroup[OBSTACLE_GROUP] = 1
        self._renderer: mujoco.Renderer | None = None

    def world_points(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            self._renderer.enable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera_id, scene_option=self.option)
        depth = self._renderer.render()
        camera = mujoco_depth_camera(self.model, WRIST_CAMERA, self.height, self.width, self.max_depth)
        cloud = DepthPointCloud([camera], table_plane=None)
        return cloud.frame_points(camera.name, depth, world_from_camera=mujoco_camera_pose(data, self.camera_id))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class SceneDepthCamera:
    """Depth images of everything a real depth camera would see (table, obstacles, robot, target object; no
    sites), for `lerobot_cape.perception` to segment as it would a real camera's frames.

    The robot is drawn as its collision hulls (the geoms the robot filter removes), not Franka's detailed
    visual meshes, whether or not the model has them: their back-projected points lie within 0.01 mm of
    the hulls (the visual meshes' within 0.6 mm, 52 mm inside), so the filter's margin can be 1 mm, and a
    96 x 96 wrist view costs the same with visual meshes loaded (render + cloud 2.2 vs 1.7 ms, load 9).
    """

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int, max_depth: float):
        self.model, self.camera_id = model, model.camera(camera).id
        self.height, self.width = height, width
        self.spec: DepthCamera = mujoco_depth_camera(model, camera, height, width, max_depth)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        for group in (TABLE_GROUP, OBSTACLE_GROUP, ROBOT_COLLISION_GROUP, TARGET_GROUP):
            self.option.geomgroup[group] = 1
        self.option.sitegroup[:] = 0
        self._renderer: mujoco.Renderer | None = None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """(height, width) float32 z-depth in metres (the far plane where nothing is hit)."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
            self._renderer.enable_depth_rendering()
        self._renderer.update_scene(data, camera=self.camera_id, scene_option=self.option)
        return self._renderer.render()

    def pose(self, data: mujoco.MjData) -> np.ndarray:
        return mujoco_camera_pose(data, self.camera_id)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class SceneCamera:
    """RGB frames of the whole scene for videos: shadows and MSAA off (the model sets offsamples=0)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        self.model = model
        self.height, self.width = height, width
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 0
        for group in (TABLE_GROUP, OBSTACLE_GROUP, ROBOT_VISUAL_GROUP, TARGET_GROUP):
            self.option.geomgroup[group] = 1
        self.option.sitegroup[:] = 0
        self._renderer: mujoco.Renderer | None = None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.height, self.width)
        self._renderer.update_scene(data, camera=SCENE_CAMERA, scene_option=self.option)
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
