"""Depth frames -> `observation.point_cloud` as a LeRobot processor step, for a policy's preprocessor.

    pre = prepend_depth_step(pre, DepthToPointCloudProcessorStep(cameras=[...], ...))
    batch = pre({"observation.state": pose, "observation.goal": goal,
                 "observation.images.wrist_depth": depth,          # (H, W, 1) uint16 mm, as RealSense gives
                 "observation.joint_positions": q})                # (7,) rad, for the robot filter and mounts
    policy.select_action(batch)                                    # sees observation.point_cloud (+ mask)

The step keeps the cloud accumulated since `reset()` (the pipeline's `reset()`, called with the policy's).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, PolicyProcessorPipeline

from lerobot_cape.constants import OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_POINT_CLOUD_VELOCITY
from lerobot_cape.perception.camera import PinholeIntrinsics
from lerobot_cape.perception.depth_cloud import DepthCamera, DepthPointCloud
from lerobot_cape.perception.filters import KeepOutBox, RobotBodyFilter, TablePlane

OBS_IMAGES = "observation.images"
OBS_JOINT_POSITIONS = "observation.joint_positions"
BUNDLED_PANDA = "panda"


def camera_pose_key(name: str) -> str:
    """Observation key of a per-frame world_from_camera (4 x 4) that overrides the camera's "
    "configured pose."""
    return f"observation.camera_pose.{name}"


def camera_from_dict(entry: dict[str, Any]) -> DepthCamera:
    entry = dict(entry)
    intrinsics = entry.pop("intrinsics")
    if not isinstance(intrinsics, dict):
        raise ValueError(
            f"cameras[].intrinsics: expected a dict with fx, fy, cx, cy, width, height, got {intrinsics!r}"
        )
    return DepthCamera(intrinsics=PinholeIntrinsics(**intrinsics), **entry)


def camera_to_dict(camera: DepthCamera) -> dict[str, Any]:
    entry = {k: getattr(camera, k) for k in ("name", "depth_unit", "mount_body", "min_depth", "max_depth")}
    entry["intrinsics"] = camera.intrinsics.as_dict()
    for key in ("world_from_camera", "body_from_camera"):
        value = getattr(camera, key)
        entry[key] = None if value is None else np.asarray(value, dtype=float).tolist()
    return entry


def _robot_model(robot_mjcf: str | None):
    if robot_mjcf is None:
        return None
    if robot_mjcf == BUNDLED_PANDA:
        from lerobot_cape.robot.panda_model import load_panda_scene

        return load_panda_scene()
    import mujoco

    return mujoco.MjModel.from_xml_path(robot_mjcf)


def _as_numpy(value) -> np.ndarray:
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


@dataclass
class DepthToPointCloudProcessorStep(ObservationProcessorStep):
    """Depth images of one or more cameras -> the fixed-size obstacle cloud `observation.point_cloud` and its
    mask (`lerobot_cape.perception.DepthPointCloud` does the work; see its docstring for the order).

    cameras: one dict per camera (`camera_to_dict(DepthCamera(...))`): its frame is
    `observation.images.<name>`.
    robot_mjcf: "panda" (the bundled model), a path to the robot's MJCF, or None (no robot filter).
    joint_names: the joints `observation.joint_positions` lists, in order (default: the model's
    hinges/slides).
    keep_out: boxes (center, half_size, rotation, margin dicts) always removed, world frame;
    keep_out_key: optional observation key of a (6,) per-frame box (centre, half-sizes), e.g. the target.
    point_cloud_size: P, rows of the output (LeRobot's env feature `point_cloud_size`).
    seed: of the random subsampling above P points, re-applied at every `reset()`.
    drop_images: remove the depth frames from the observation once used (the policy does not read them).
    pixel_stride: s (default 1) or "auto": back-project every s-th pixel of every s-th row (`DepthPointCloud`).
    voxel_max_age_s: None (default) keeps every voxel seen since `reset()`; seconds: voxels no frame has seen
        for that long are dropped (`TimedVoxelCloud`, for obstacles that move). A frame's time is the
        observation's `time_key` (s) when given, else the number of frames before it x `frame_period_s`.
    point_motion: also `observation.point_cloud_velocity` (P, 3), each row's velocity as successive frames show
        it (`DepthPointCloud(point_motion=True)`, `part_motion.PartMotion`), for a policy with
        `obstacle_motion=observed`; needs `voxel_max_age_s`.
    """

    cameras: list[dict[str, Any]] = field(default_factory=list)
    robot_mjcf: str | None = BUNDLED_PANDA
    joint_names: list[str] | None = None
    robot_margin: float = 0.02
    table_normal: tuple[float, float, float] | None = (0.0, 0.0, 1.0)
    table_offset: float = 0.0
    table_margin: float = 0.01
    keep_out: list[dict[str, Any]] = field(default_factory=list)
    keep_out_key: str | None = None
    keep_out_margin: float = 0.01
    voxel_size: float = 0.01
    point_cloud_size: int = 2048
    accumulate: bool = True
    seed: int = 0
    drop_images: bool = True
    pixel_stride: int | str = 1
    voxel_max_age_s: float | None = None
    time_key: str | None = None
    frame_period_s: float = 1.0 / 30.0
    point_motion: bool = False

    def __post_init__(self):
        cameras = [camera_from_dict(entry) if isinstance(entry, dict) else entry for entry in self.cameras]
        self.cameras = [camera_to_dict(camera) for camera in cameras]
        if (
            isinstance(self.point_cloud_size, bool)
            or not isinstance(self.point_cloud_size, int)
            or self.point_cloud_size < 1
        ):
            raise ValueError(f"point_cloud_size: expected a positive int, got {self.point_cloud_size!r}")
        model = _robot_model(self.robot_mjcf)
        robot = None if model is None else RobotBodyFilter(model, self.joint_names, margin=self.robot_margin)
        table = (
            None
            if self.table_normal is None
            else TablePlane(tuple(self.table_normal), self.table_offset, self.table_margin)
        )
        self._names = [camera.name for camera in cameras]
        self._make = lambda: DepthPointCloud(
            cameras,
            self.voxel_size,
            table,
            tuple(KeepOutBox(**box) for box in self.keep_out),
            robot,
            self.accumulate,
            self.pixel_stride,
            self.voxel_max_age_s,
            self.point_motion,
        )
        self._template = self._make()
        self.reset()

    def reset(self) -> None:
        self._clouds: list[DepthPointCloud] = []
        self._rng = np.random.default_rng(self.seed)
        self._frames = 0

    def _cloud_for(self, index: int) -> DepthPointCloud:
        while len(self._clouds) <= index:
            self._clouds.append(self._template if not self._clouds else self._make())
            self._clouds[-1].reset()
        return self._clouds[index]

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        frames = {}
        for name in self._names:
            key = f"{OBS_IMAGES}.{name}"
            if key not in observation:
                raise ValueError(
                    f"{key}: expected the camera's depth frame in the observation, got keys "
                    f"{sorted(observation)}"
                )
            frames[name] = _as_numpy(observation[key])
        batched = next(iter(frames.values())).ndim == 4
        batch_size = next(iter(frames.values())).shape[0] if batched else 1

        def per_sample(key: str):
            if key not in observation:
                return [None] * batch_size
            value = (
                _as_numpy(observation[key]).reshape(batch_size, -1)
                if batched
                else [_as_numpy(observation[key])]
            )
            return list(value)

        joints = per_sample(OBS_JOINT_POSITIONS)
        times = per_sample(self.time_key) if self.time_key else [None] * batch_size
        times = [self._frames * self.frame_period_s if t is None else float(np.asarray(t).reshape(-1)[0])
                 for t in times]
        self._frames += 1
        boxes = per_sample(self.keep_out_key) if self.keep_out_key else [None] * batch_size
        clouds, masks, velocities = [], [], []
        for index in range(batch_size):
            state = self._cloud_for(index)
            extra = ()
            if boxes[index] is not None:
                box = np.asarray(boxes[index], dtype=float).reshape(-1)
                if box.shape != (6,):
                    raise ValueError(
                        f"{self.keep_out_key}: expected (6,) centre and half-sizes (m), got shape {box.shape}"
                    )
                extra = (KeepOutBox(tuple(box[:3]), tuple(box[3:]), margin=self.keep_out_margin),)
            saved = state.keep_out
            state.keep_out = saved + extra
            try:
                for name in self._names:
                    frame = frames[name][index] if batched else frames[name]
                    pose = observation.get(camera_pose_key(name))
                    if pose is not None:
                        pose = _as_numpy(pose).reshape(batch_size, 4, 4)[index]
                    state.add_frame(name, frame, joints[index], pose, time=times[index])
            finally:
                state.keep_out = saved
            cloud, mask, moving = state.cloud_and_velocities(self.point_cloud_size, self._rng)
            clouds.append(cloud)
            masks.append(mask)
            velocities.append(moving)
        if self.drop_images:
            for name in self._names:
                observation.pop(f"{OBS_IMAGES}.{name}")
        cloud, mask = np.stack(clouds), np.stack(masks)
        observation[OBS_POINT_CLOUD] = torch.from_numpy(cloud if batched else cloud[0])
        observation[OBS_POINT_CLOUD_MASK] = torch.from_numpy(mask if batched else mask[0])
        if self.point_motion:
            moving = np.stack(velocities)
            observation[OBS_POINT_CLOUD_VELOCITY] = torch.from_numpy(moving if batched else moving[0])
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            key: getattr(self, key)
            for key in (
                "cameras",
                "robot_mjcf",
                "joint_names",
                "robot_margin",
                "table_normal",
                "table_offset",
                "table_margin",
                "keep_out",
                "keep_out_key",
                "keep_out_margin",
                "voxel_size",
                "point_cloud_size",
                "accumulate",
                "seed",
                "drop_images",
                "pixel_stride",
                "voxel_max_age_s",
                "time_key",
                "frame_period_s",
                "point_motion",
            )
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if self.drop_images:
            for name in self._names:
                observation.pop(f"{OBS_IMAGES}.{name}", None)
        observation[OBS_POINT_CLOUD] = PolicyFeature(type=FeatureType.ENV, shape=(self.point_cloud_size, 3))
        observation[OBS_POINT_CLOUD_MASK] = PolicyFeature(
            type=FeatureType.ENV, shape=(self.point_cloud_size,)
        )
        if self.point_motion:
            observation[OBS_POINT_CLOUD_VELOCITY] = PolicyFeature(type=FeatureType.ENV,
                                                                  shape=(self.point_cloud_size, 3))
        return {**features, PipelineFeatureType.OBSERVATION: observation}


def prepend_depth_step(
    preprocessor: PolicyProcessorPipeline, step: DepthToPointCloudProcessorStep
) -> PolicyProcessorPipeline:
    """The policy's preprocessor with `step` first, so raw (unbatched, CPU) frames reach it."""
    return PolicyProcessorPipeline(
        steps=[step, *preprocessor.steps],
        name=preprocessor.name,
        to_transition=preprocessor.to_transition,
        to_output=preprocessor.to_output,
    )
