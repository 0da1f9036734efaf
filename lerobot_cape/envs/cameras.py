"""Offscreen cameras: the wrist depth camera that builds the limited-regime cloud, and the video camera.

Both render through MuJoCo's `Renderer` (EGL when MUJOCO_GL=egl) and are created on first use, so a
full-regime environment that is never rendered opens no GL context.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.envs.mjcf import SCENE_CAMERA, TARGET_GROUP
from lerobot_cape.envs.point_cloud import depth_to_world_points
from lerobot_cape.robot.panda_model import OBSTACLE_GROUP, ROBOT_VISUAL_GROUP, TABLE_GROUP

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
        return depth_to_world_points(
            depth, self.fovy, data.cam_xpos[self.camera_id], data.cam_xmat[self.camera_id], self.max_depth
        )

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
