"""Depth frames of one or more cameras -> the obstacle cloud the `cape` policy plans against.

Per frame: depth in metres (`depth_unit`), pixels outside (min_depth, max_depth) dropped (0, NaN and the
far plane are invalid), back-projection through the camera's ray grid, the table plane removed on the way;
then one point per voxel, the keep-out box and the robot's own body removed, and the rest added to the
cloud accumulated since `reset()` over every camera. `cloud(P)` is the fixed-size cloud and its mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from lerobot_cape.perception.camera import (
    PinholeIntrinsics,
    RayGrid,
    as_depth_image,
    auto_pixel_stride,
    check_rigid_transform,
    depth_scale,
)
from lerobot_cape.perception.filters import KeepOutBox, RobotBodyFilter, TablePlane
from lerobot_cape.perception.part_motion import PartMotion
from lerobot_cape.perception.time_window import TimedVoxelCloud
from lerobot_cape.perception.voxels import (
    VoxelCloud,
    _HashTable,
    fixed_size_cloud,
    fixed_size_cloud_and_velocities,
    voxel_downsample,
)

# MuJoCo cameras look along -z with y up; OpenCV (and RealSense) cameras along +z with y down.
MUJOCO_FROM_OPENCV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class DepthCamera:
    """One depth camera.

    name: the frame's key is `observation.images.<name>` (LeRobot records a RealSense depth stream of camera
        `<cam>` as `observation.images.<cam>_depth`, (H, W, 1) uint16 millimetres).
    intrinsics: pinhole model of the depth stream (after any alignment to colour, use that stream's).
    depth_unit: "mm" or "m", the unit of the values in the frame.
    world_from_camera: 4 x 4 pose of a fixed camera (OpenCV axes); or None for a camera on the robot, then
    mount_body: the robot model's body the camera is fixed to, and body_from_camera its hand-eye calibration.
    min_depth / max_depth: valid range (m); RealSense reports 0 for "no reading".
    """

    name: str
    intrinsics: PinholeIntrinsics
    depth_unit: str = "mm"
    world_from_camera: tuple | None = None
    mount_body: str | None = None
    body_from_camera: tuple | None = None
    min_depth: float = 0.05
    max_depth: float = 2.0

    def __post_init__(self):
        depth_scale(self.depth_unit)
        if (self.world_from_camera is None) == (self.mount_body is None):
            raise ValueError(
                f"camera {self.name}: expected either world_from_camera (a fixed camera) or mount_body with "
                "body_from_camera (a camera on the robot), got "
                f"world_from_camera={self.world_from_camera is not None}, "
                f"mount_body={self.mount_body!r}"
            )
        if self.world_from_camera is not None:
            check_rigid_transform(f"camera {self.name}: world_from_camera", self.world_from_camera)
        else:
            check_rigid_transform(f"camera {self.name}: body_from_camera", self.body_from_camera)
        if not (0 <= self.min_depth < self.max_depth and np.isfinite(self.max_depth)):
            raise ValueError(
                f"camera {self.name}: expected 0 <= min_depth < max_depth (finite, m), got "
                f"{self.min_depth}, {self.max_depth}"
            )


def mujoco_depth_camera(
    model: mujoco.MjModel, camera: str, height: int, width: int, max_depth: float, name: str | None = None
) -> DepthCamera:
    """The DepthCamera that a MuJoCo model's camera renders: intrinsics from its fovy, metres, and its pose
    (fixed in the world, or mounted on its body), so a simulated frame takes the real camera's path."""
    cam = model.camera(camera)
    intrinsics = PinholeIntrinsics.from_fovy(float(model.cam_fovy[cam.id]), height, width)
    local = np.eye(4)
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, model.cam_quat[cam.id])
    local[:3, :3] = rotation.reshape(3, 3) @ MUJOCO_FROM_OPENCV
    local[:3, 3] = model.cam_pos[cam.id]
    body = int(model.cam_bodyid[cam.id])
    as_tuple = tuple(map(tuple, local))
    common = {
        "name": name or camera,
        "intrinsics": intrinsics,
        "depth_unit": "m",
        "max_depth": max_depth,
        "min_depth": 1e-3,
    }
    if body == 0:
        return DepthCamera(world_from_camera=as_tuple, **common)
    return DepthCamera(mount_body=model.body(body).name, body_from_camera=as_tuple, **common)


def mujoco_camera_pose(data: mujoco.MjData, camera_id: int) -> np.ndarray:
    """world_from_camera (OpenCV axes) of a MuJoCo camera in the current state."""
    pose = np.eye(4)
    pose[:3, :3] = data.cam_xmat[camera_id].reshape(3, 3) @ MUJOCO_FROM_OPENCV
    pose[:3, 3] = data.cam_xpos[camera_id]
    return pose


class DepthPointCloud:
    """Turns depth frames into an accumulated, filtered obstacle cloud (see the module docstring).

    Args:
        cameras: the DepthCameras whose frames `add_frame` takes (by name).
        voxel_size: one point per voxel of this edge (m), per frame and in the accumulated cloud.
        table_plane: the table to remove, or None.
        keep_out: boxes whose points are removed (the target object), in the world frame.
        robot: the robot's body to remove (and to pose mounted cameras), or None.
        accumulate: keep the points of earlier frames (a camera that moves builds up a map); False keeps
            only the latest frame of each camera.
        pixel_stride: back-project every s-th pixel of every s-th row (1, the default: every pixel); "auto"
            picks per camera the largest s whose samples stay one voxel apart at its max_depth
            (`auto_pixel_stride`): 2 for the benchmark's 640 x 480 front camera (fx 515 px, 2.5 m), which
            then keeps 365 of its 476 voxels, every other one within 12.9 mm, for 2.24 instead of 2.69 ms
            a frame (idle); 1 for the env's cameras and for a RealSense D435 at 640 x 480 (fx ~385 px) to 2 m.
        max_age: None (default): the accumulated cloud keeps every voxel; seconds: it drops voxels no frame
            has seen for that long (`TimedVoxelCloud`, for obstacles that move; `add_frame` then needs `time`).
        point_motion: estimate how the points move, each camera's frames registered part by part against its
            previous frame (`part_motion.PartMotion`); `velocities` then gives them. Needs `max_age` and
            `accumulate` (a cloud that keeps every voxel keeps a moving obstacle's old places as still points).
    """

    def __init__(
        self,
        cameras: list[DepthCamera],
        voxel_size: float = 0.01,
        table_plane: TablePlane | None = TablePlane(),
        keep_out: tuple[KeepOutBox, ...] = (),
        robot: RobotBodyFilter | None = None,
        accumulate: bool = True,
        pixel_stride: int | str = 1,
        max_age: float | None = None,
        point_motion: bool = False,
    ):
        if not isinstance(point_motion, bool):
            raise ValueError(f"point_motion: expected true or false, got {point_motion!r}")
        if point_motion and (max_age is None or not accumulate):
            raise ValueError(f"point_motion: expected with max_age (seconds) and accumulate, got max_age={max_age!r}, "
                             f"accumulate={accumulate!r}")
        if not cameras:
            raise ValueError("cameras: expected at least one DepthCamera, got none")
        if pixel_stride != "auto" and (isinstance(pixel_stride, bool) or not isinstance(pixel_stride, int)
                                       or pixel_stride < 1):
            raise ValueError(f"pixel_stride: expected 'auto' or a positive int, got {pixel_stride!r}")
        self.cameras = {camera.name: camera for camera in cameras}
        self.pixel_strides = {
            c.name: auto_pixel_stride(c.intrinsics, c.max_depth, voxel_size) if pixel_stride == "auto" else pixel_stride
            for c in cameras
        }
        self._rays = {camera.name: RayGrid(camera.intrinsics, self.pixel_strides[camera.name]) for camera in cameras}
        mounted = [c for c in cameras if c.mount_body is not None]
        self._mount_ids = (
            {c.name: robot.model.body(c.mount_body).id for c in mounted} if robot is not None else {}
        )
        self.voxel_size = float(voxel_size)
        self.table_plane, self.keep_out, self.robot, self.accumulate = (
            table_plane,
            tuple(keep_out),
            robot,
            accumulate,
        )
        self._table = _HashTable()
        self.max_age = max_age
        self.point_motion = point_motion
        self.reset()

    def reset(self) -> None:
        """Forget every point seen (a new episode)."""
        # With max_age, voxels not seen again for max_age seconds are dropped (time_window.py).
        self.seen = (
            VoxelCloud(self.voxel_size) if self.max_age is None else TimedVoxelCloud(self.voxel_size, self.max_age)
        )
        self._latest: dict[str, np.ndarray] = {}
        self._motion = {name: PartMotion() for name in self.cameras} if self.point_motion else {}

    def camera_pose(self, name: str, world_from_camera=None) -> np.ndarray:
        """The camera's world pose: given, fixed, or its mount body's pose (robot posed first) times "
        "the mount."""
        camera = self.cameras[name]
        if world_from_camera is not None:
            return check_rigid_transform(f"camera {name}: world_from_camera", world_from_camera)
        if camera.world_from_camera is not None:
            return np.asarray(camera.world_from_camera, dtype=np.float64)
        if name not in self._mount_ids:
            raise ValueError(
                f"camera {name}: expected a world_from_camera for a camera mounted on "
                f"{camera.mount_body!r} when "
                f"no robot model poses it, got None"
            )
        body = self._mount_ids[name]
        world_from_body = np.eye(4)
        world_from_body[:3, :3] = self.robot.data.xmat[body].reshape(3, 3)
        world_from_body[:3, 3] = self.robot.data.xpos[body]
        return world_from_body @ np.asarray(camera.body_from_camera, dtype=np.float64)

    def frame_points(self, name: str, depth, joint_positions=None, world_from_camera=None) -> np.ndarray:
        """The obstacle points of one frame, one per voxel, world frame (float32)."""
        return self._frame_points_and_keys(name, depth, joint_positions, world_from_camera)[0]

    def _frame_points_and_keys(self, name: str, depth, joint_positions, world_from_camera):
        if name not in self.cameras:
            raise ValueError(f"camera: expected one of {sorted(self.cameras)}, got {name!r}")
        camera = self.cameras[name]
        depth = as_depth_image(f"observation.images.{name}", depth, camera.intrinsics)
        if self.robot is not None:
            if joint_positions is None:
                raise ValueError(
                    f"joint_positions: expected the robot's {len(self.robot.joint_names)} joint "
                    "positions, got None"
                )
            self.robot.pose(joint_positions)
        pose = self.camera_pose(name, world_from_camera)
        plane = self.table_plane.as_tuple() if self.table_plane is not None else None
        points = self._rays[name].world_points(
            depth, depth_scale(camera.depth_unit), pose, camera.min_depth, camera.max_depth, plane
        )
        points, keys = voxel_downsample(points, self.voxel_size, self._table)
        keep = np.ones(len(points), dtype=bool)
        for box in self.keep_out:
            keep &= ~box.inside(points)
        if self.robot is not None:
            keep[keep] = self.robot.outside(points[keep])
        return points[keep], keys[keep]

    def add_frame(self, name: str, depth, joint_positions=None, world_from_camera=None,
                  time: float | None = None) -> np.ndarray:
        """Adds one camera's frame to the cloud; returns that frame's obstacle points. `time` (s): when the
        frame was taken, needed with `max_age`."""
        points, keys = self._frame_points_and_keys(name, depth, joint_positions, world_from_camera)
        if self.accumulate:
            if self.point_motion:
                self.seen.add(points, keys, time=time, velocities=self._motion[name].update(points, time))
            else:
                self.seen.add(points, keys, time=time)
        else:
            self._latest[name] = points
        return points

    @property
    def points(self) -> np.ndarray:
        """Every obstacle point kept so far (accumulated), or the latest frame of each camera."""
        if self.accumulate:
            return self.seen.points
        return np.concatenate(list(self._latest.values())) if self._latest else np.zeros((0, 3), np.float32)

    @property
    def velocities(self) -> np.ndarray:
        """(len(points), 3) m/s of `points` (`point_motion`): what the latest frames show moving, else 0."""
        if not self.point_motion:
            return np.zeros_like(self.points)
        return self.seen.velocities

    def cloud(self, n_points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(n_points, 3) cloud and (n_points,) mask: real points first, zero padding marked 0."""
        return fixed_size_cloud(self.points, n_points, rng)

    def cloud_and_velocities(self, n_points: int, rng: np.random.Generator
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`cloud` (the same rows for the same generator state) and the rows' velocities."""
        return fixed_size_cloud_and_velocities(self.points, self.velocities, n_points, rng)
