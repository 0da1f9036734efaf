import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE, TASK_DESCRIPTION
from lerobot_cape.data.conversion import (
    MAX_FRAMES,
    WAYPOINT_SPACING,
    episode_frames,
    poses_from_position_euler,
    poses_from_position_quaternion,
    resample_by_path_length,
)
from lerobot_cape.rotations import rot6d_to_matrix

EXAMPLE = Path(__file__).parents[2] / "examples" / "convert_own_trajectories.py"
DOWN_WXYZ = np.array([0.0, 1.0, 0.0, 0.0])


def test_quaternions_in_either_order_give_the_same_pose():
    positions = np.array([[0.5, 0.1, 0.2]])
    wxyz = poses_from_position_quaternion(positions, 3.0 * DOWN_WXYZ[None])
    xyzw = poses_from_position_quaternion(positions, DOWN_WXYZ[None, [1, 2, 3, 0]], scalar_first=False)
    np.testing.assert_allclose(wxyz, xyzw)
    np.testing.assert_allclose(wxyz[0, :3], positions[0])
    np.testing.assert_allclose(rot6d_to_matrix(wxyz[0, 3:]), np.diag([1.0, -1.0, -1.0]), atol=1e-12)


def test_roll_pitch_yaw_gives_the_same_pose_as_the_quaternion():
    positions = np.array([[0.5, 0.1, 0.2]])
    from_euler = poses_from_position_euler(positions, np.array([[np.pi, 0.0, 0.0]]))
    np.testing.assert_allclose(from_euler, poses_from_position_quaternion(positions, DOWN_WXYZ[None]), atol=1e-12)


def test_malformed_inputs_are_refused_with_the_field_named():
    with pytest.raises(ValueError, match="quaternions"):
        poses_from_position_quaternion(np.zeros((2, 3)), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="positions"):
        poses_from_position_euler(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="poses"):
        episode_frames(np.zeros((MAX_FRAMES + 1, 9)))


def test_resampling_places_a_waypoint_every_0_025m_and_keeps_both_ends():
    positions = np.linspace([0.3, 0.0, 0.1], [0.8, 0.0, 0.1], 333)
    poses = poses_from_position_quaternion(positions, np.tile(DOWN_WXYZ, (len(positions), 1)))
    waypoints = resample_by_path_length(poses)
    assert len(waypoints) == 21
    np.testing.assert_allclose(np.diff(waypoints[:, 0]), WAYPOINT_SPACING, atol=1e-9)
    np.testing.assert_allclose(waypoints[[0, -1]], poses[[0, -1]])


def test_episode_frames_act_towards_the_next_waypoint_and_end_on_the_goal():
    poses = np.arange(4 * 9, dtype=float).reshape(4, 9)
    frames = episode_frames(poses)
    assert [frame["task"] for frame in frames] == [TASK_DESCRIPTION] * 4
    np.testing.assert_array_equal([f[ACTION] for f in frames], poses[[1, 2, 3, 3]])
    np.testing.assert_array_equal([f[OBS_STATE] for f in frames], poses)
    np.testing.assert_array_equal([f[OBS_GOAL] for f in frames], poses[[3, 3, 3, 3]])


def test_the_example_writes_a_dataset_lerobot_can_load(tmp_path):
    root = tmp_path / "my_demos"
    subprocess.run([sys.executable, str(EXAMPLE), "--root", str(root), "--num-trajectories", "3"], check=True)
    dataset = LeRobotDataset("local/my_demos", root=root)
    assert dataset.meta.total_episodes == 3
    assert dataset[0][OBS_GOAL].shape == (9,)
