"""End-effector trajectories -> the LeRobotDataset layout the `cape` policy trains on.

Feature names the policy expects (all float32, shape (9,), one row per frame at fps = 10):
- ``observation.state`` (`OBS_STATE`): the current TCP pose;
- ``observation.goal`` (`OBS_GOAL`): the episode's goal TCP pose (constant within an episode);
- ``action`` (`ACTION`): the next waypoint; the last frame's action is the goal itself;
- task string ``TASK_DESCRIPTION`` on every frame.
A pose is [x, y, z] in metres in the world frame (tabletop surface at z = 0, robot base at the
origin facing +x) followed by the first two columns of the rotation matrix (`POSE_NAMES`).
Consecutive waypoints are `WAYPOINT_SPACING` = 0.025 m of TCP path apart (~0.25 m/s at 10 Hz), at
most `MAX_FRAMES` = 48 frames per episode; the last one lies on the goal.

API
---
``poses_from_position_quaternion(positions, quaternions, scalar_first=True) -> (T, 9)``
``poses_from_position_euler(positions, angles, order="xyz") -> (T, 9)`` (order as in
`lerobot_cape.rotations.euler_to_matrix`: lower case extrinsic, upper case intrinsic).
``resample_by_path_length(poses, spacing=WAYPOINT_SPACING) -> (K, 9)``: waypoints evenly spaced
along the TCP path, first and last kept; ``waypoint_arc_lengths(positions, spacing)``.
``episode_frames(poses) -> list[dict]``: the frames of one episode (state, goal, action, task).
``dataset_features() -> dict``: the `features` argument of `LeRobotDataset.create`.
``write_dataset(episodes, root, repo_id=..., show_progress=False) -> LeRobotDataset``: one episode
per (T, 9) pose array, written and finalized (LeRobotDataset v3, no videos).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
from datasets.utils.logging import disable_progress_bar
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import STATS_PATH
from lerobot.utils.io_utils import load_json, write_json
from tqdm import tqdm

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE, POSE_DIM, TASK_DESCRIPTION
from lerobot_cape.rotations import (
    euler_to_matrix,
    matrix_to_rot6d,
    pose_from_position_matrix,
    pose_from_position_quat,
    rot6d_to_matrix,
)

FPS = 10
WAYPOINT_SPACING = 0.025
MAX_FRAMES = 48
POSE_NAMES = ["x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32"]
DEFAULT_REPO_ID = "local/cape_panda_rrt"


def _positions(positions: np.ndarray, length: int | None = None) -> np.ndarray:
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or (length is not None and len(positions) != length):
        raise ValueError(f"positions: expected shape (T, 3) metres, got {positions.shape}")
    return positions


def poses_from_position_quaternion(
    positions: np.ndarray, quaternions: np.ndarray, scalar_first: bool = True
) -> np.ndarray:
    """`scalar_first=False` accepts [x, y, z, w] (ROS, SciPy); quaternions need not be normalised."""
    quaternions = np.asarray(quaternions, dtype=np.float64)
    positions = _positions(positions, len(quaternions))
    if quaternions.ndim != 2 or quaternions.shape[1] != 4:
        raise ValueError(f"quaternions: expected shape (T, 4), got {quaternions.shape}")
    if not scalar_first:
        quaternions = quaternions[:, [3, 0, 1, 2]]
    norms = np.linalg.norm(quaternions, axis=1, keepdims=True)
    if np.any(norms < 1e-9):
        raise ValueError("quaternions: expected non-zero quaternions, got a zero row")
    return pose_from_position_quat(positions, quaternions / norms)


def poses_from_position_euler(positions: np.ndarray, angles: np.ndarray, order: str = "xyz") -> np.ndarray:
    """Angles in radians; `order="xyz"` is roll, pitch, yaw about the fixed axes (ROS RPY)."""
    angles = np.asarray(angles, dtype=np.float64)
    positions = _positions(positions, len(angles))
    if angles.ndim != 2 or angles.shape[1] != 3:
        raise ValueError(f"angles: expected shape (T, 3) radians, got {angles.shape}")
    return pose_from_position_matrix(positions, euler_to_matrix(angles, order))


def _poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != POSE_DIM or len(poses) < 1:
        raise ValueError(f"poses: expected shape (T, {POSE_DIM}) with T >= 1, got {poses.shape}")
    return poses


def waypoint_arc_lengths(positions: np.ndarray, spacing: float = WAYPOINT_SPACING) -> tuple[np.ndarray, np.ndarray]:
    """(arc length at every input sample, arc lengths of the waypoints): 0, spacing, 2 spacing, ...
    and the full length last, so the final gap is in (0, spacing]."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    return arc, np.append(np.arange(0.0, arc[-1], spacing), arc[-1])


def resample_by_path_length(poses: np.ndarray, spacing: float = WAYPOINT_SPACING) -> np.ndarray:
    """Rotations are interpolated linearly in 6-D and re-orthonormalised: exact enough between
    the closely spaced samples of a recorded or planned trajectory."""
    poses = _poses(poses)
    # Drop repeated positions (a robot standing still), which np.interp cannot place.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1) > 0])
    keep[-1] = True
    poses = poses[keep]
    arc, targets = waypoint_arc_lengths(poses[:, :3], spacing)
    if arc[-1] == 0.0:
        return poses[[0, -1]] if len(poses) > 1 else poses
    resampled = np.stack([np.interp(targets, arc, poses[:, i]) for i in range(POSE_DIM)], axis=1)
    resampled[:, 3:] = matrix_to_rot6d(rot6d_to_matrix(resampled[:, 3:]))
    resampled[-1] = poses[-1]
    return resampled


def episode_frames(poses: np.ndarray) -> list[dict]:
    """Frame t: state = pose t, action = pose t+1 (the goal on the last frame), goal = last pose."""
    poses = _poses(poses).astype(np.float32)
    if len(poses) > MAX_FRAMES:
        raise ValueError(f"poses: expected at most {MAX_FRAMES} waypoints per episode, got {len(poses)}")
    actions = np.concatenate([poses[1:], poses[-1:]])
    return [
        {OBS_STATE: state, OBS_GOAL: poses[-1], ACTION: action, "task": TASK_DESCRIPTION}
        for state, action in zip(poses, actions, strict=False)
    ]


def dataset_features() -> dict:
    pose = {"dtype": "float32", "shape": (POSE_DIM,), "names": POSE_NAMES}
    return {OBS_STATE: dict(pose), OBS_GOAL: dict(pose), ACTION: dict(pose)}


def write_dataset(
    episodes: Iterable[np.ndarray],
    root: str | Path,
    repo_id: str = DEFAULT_REPO_ID,
    show_progress: bool = False,
    total: int | None = None,
) -> LeRobotDataset:
    """`root` must not exist yet (LeRobot refuses to overwrite a dataset)."""
    # One "Map" bar per saved episode from Hugging Face `datasets` would drown our own bar.
    disable_progress_bar()
    # pyav named outright: there are no videos to decode, and LeRobot's default probe for torchcodec
    # prints a long traceback wherever FFmpeg's shared libraries are missing.
    dataset = LeRobotDataset.create(repo_id, fps=FPS, features=dataset_features(), root=root, use_videos=False,
                                    video_backend="pyav")
    for poses in tqdm(episodes, total=total, disable=not show_progress, unit="traj"):
        for frame in episode_frames(poses):
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    _sort_stats(Path(root))
    return dataset


def _sort_stats(root: Path) -> None:
    # LeRobot aggregates stats over a set of feature keys, whose order follows the per-process hash
    # seed; sorting them makes a dataset's files byte-identical from run to run.
    stats_path = root / STATS_PATH
    stats = load_json(stats_path)
    write_json({key: stats[key] for key in sorted(stats)}, stats_path)
