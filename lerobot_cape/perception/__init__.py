"""From depth cameras to the obstacle cloud: back-projection, table / robot / keep-out removal, voxels and
accumulation, and (`part_motion.py`) how the points move.

`DepthPointCloud` is the library object (the env's wrist regime uses it); `DepthToPointCloudProcessorStep`
is the same as a LeRobot processor step for a policy's preprocessor. Frames, units and conventions:
`camera.py`; what is removed: `filters.py`.
"""

from lerobot_cape.perception.camera import PinholeIntrinsics, check_rigid_transform
from lerobot_cape.perception.depth_cloud import (
    DepthCamera,
    DepthPointCloud,
    mujoco_camera_pose,
    mujoco_depth_camera,
)
from lerobot_cape.perception.filters import KeepOutBox, RobotBodyFilter, TablePlane, robot_collision_geoms
from lerobot_cape.perception.part_motion import PartMotion
from lerobot_cape.perception.time_window import TimedVoxelCloud
from lerobot_cape.perception.voxels import (
    VoxelCloud,
    fixed_size_cloud,
    fixed_size_cloud_and_velocities,
    voxel_downsample,
)

__all__ = [
    "DepthCamera",
    "DepthPointCloud",
    "KeepOutBox",
    "PartMotion",
    "PinholeIntrinsics",
    "RobotBodyFilter",
    "TablePlane",
    "TimedVoxelCloud",
    "VoxelCloud",
    "check_rigid_transform",
    "fixed_size_cloud",
    "fixed_size_cloud_and_velocities",
    "mujoco_camera_pose",
    "mujoco_depth_camera",
    "robot_collision_geoms",
    "voxel_downsample",
]
