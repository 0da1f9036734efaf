import filecmp

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE, TASK_DESCRIPTION
from lerobot_cape.data.conversion import DEFAULT_REPO_ID, FPS, MAX_FRAMES, WAYPOINT_SPACING
from lerobot_cape.data.demonstrations import DemonstrationGenerator
from lerobot_cape.data.make_dataset import PLOT_NAME, make_dataset
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import table_geom_ids
from lerobot_cape.robot.workspace import MAX_TCP_HEIGHT, MIN_START_GOAL_DISTANCE, MIN_TCP_HEIGHT
from lerobot_cape.rotations import rotation_angle_between


@pytest.fixture(scope="module")
def dataset(dataset_root):
    return LeRobotDataset(DEFAULT_REPO_ID, root=dataset_root)


@pytest.fixture(scope="module")
def episodes(dataset):
    frames = dataset.hf_dataset.with_format("numpy")[:]
    by_episode = []
    for index in range(dataset.meta.total_episodes):
        rows = frames["episode_index"] == index
        by_episode.append({key: np.asarray(frames[key][rows]) for key in (OBS_STATE, OBS_GOAL, ACTION)})
    return by_episode


@pytest.fixture(scope="module")
def demonstrations(num_trajectories, dataset_seed):
    generator = DemonstrationGenerator()
    return [generator.generate(dataset_seed, index) for index in range(num_trajectories)]


def test_dataset_loads_back_with_lerobot_with_the_policy_features(dataset, num_trajectories):
    assert dataset.meta.total_episodes == num_trajectories
    assert dataset.fps == FPS
    for key in (OBS_STATE, OBS_GOAL, ACTION):
        assert dataset.meta.features[key]["shape"] == (9,)
    item = dataset[0]
    assert item[OBS_STATE].shape == (9,) and item[ACTION].dtype == torch.float32
    assert item["task"] == TASK_DESCRIPTION


def test_each_episode_starts_at_its_start_and_ends_at_its_goal(episodes, demonstrations):
    for episode, demonstration in zip(episodes, demonstrations, strict=False):
        state, goal, action = episode[OBS_STATE], episode[OBS_GOAL], episode[ACTION]
        task = demonstration.task
        assert np.linalg.norm(state[0, :3] - task.start_pose[:3]) < 1e-3
        assert np.linalg.norm(state[-1, :3] - task.goal_pose[:3]) < 1e-3
        assert rotation_angle_between(state[-1, 3:], task.goal_pose[3:]) < 1e-2
        assert np.linalg.norm(state[-1, :3] - state[0, :3]) >= MIN_START_GOAL_DISTANCE - 1e-3
        np.testing.assert_array_equal(goal, np.broadcast_to(state[-1], goal.shape))
        np.testing.assert_array_equal(action[:-1], state[1:])
        np.testing.assert_array_equal(action[-1], state[-1])


def test_waypoints_are_spaced_along_the_tcp_path_and_episodes_are_short_enough(episodes):
    for episode in episodes:
        steps = np.linalg.norm(np.diff(episode[OBS_STATE][:, :3], axis=0), axis=1)
        assert len(episode[OBS_STATE]) <= MAX_FRAMES
        assert np.all(steps <= WAYPOINT_SPACING + 1e-5)
        # Chords of a 0.025 m arc; only the last step may be shorter.
        assert np.all(steps[:-1] > 0.8 * WAYPOINT_SPACING)


def test_every_waypoint_respects_the_workspace_and_is_clear_of_the_table(episodes, demonstrations):
    kinematics = PandaKinematics()
    table = set(table_geom_ids(kinematics.model))
    for episode, demonstration in zip(episodes, demonstrations, strict=False):
        heights = episode[OBS_STATE][:, 2]
        assert np.all(heights >= MIN_TCP_HEIGHT - 1e-6) and np.all(heights <= MAX_TCP_HEIGHT + 1e-6)
        np.testing.assert_allclose(
            episode[OBS_STATE], [kinematics.fk(q) for q in demonstration.joint_positions], atol=1e-6
        )
        for q in demonstration.joint_positions:
            assert kinematics.is_valid(q)
            pairs = kinematics.colliding_geom_pairs(q)
            assert not any(kinematics.model.geom(name).id in table for pair in pairs for name in pair)


def test_the_same_seed_gives_identical_files_whatever_the_number_of_workers(
    dataset_root, num_trajectories, dataset_seed, tmp_path
):
    again = tmp_path / "again"
    make_dataset(num_trajectories, again, seed=dataset_seed, workers=1, show_progress=False)
    files = sorted(p.relative_to(dataset_root) for p in dataset_root.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert (dataset_root / PLOT_NAME) in {dataset_root / f for f in files}
    _, mismatch, errors = filecmp.cmpfiles(dataset_root, again, [str(f) for f in files], shallow=False)
    assert not mismatch and not errors


def test_a_different_seed_gives_different_demonstrations(dataset_seed):
    first = DemonstrationGenerator().generate(dataset_seed, 0)
    other = DemonstrationGenerator().generate(dataset_seed + 1, 0)
    assert not np.array_equal(first.poses[0], other.poses[0])


def test_an_existing_root_is_refused(dataset_root):
    with pytest.raises(ValueError, match="root"):
        make_dataset(1, dataset_root, show_progress=False)
