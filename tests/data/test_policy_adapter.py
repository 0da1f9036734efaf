"""The policy's training adapter (lerobot_cape.policy.trajectory) on episodes this package wrote."""

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.constants import ACTION, OBS_STATE
from lerobot_cape.data.conversion import DEFAULT_REPO_ID, FPS, MAX_FRAMES
from lerobot_cape.policy.trajectory import build_training_trajectory

HORIZON = 32


def test_training_samples_from_the_dataset_run_from_the_sampled_state_to_the_goal(dataset_root):
    window = {ACTION: [i / FPS for i in range(MAX_FRAMES)]}
    dataset = LeRobotDataset(DEFAULT_REPO_ID, root=dataset_root, delta_timestamps=window)
    episode_index = np.asarray(dataset.hf_dataset["episode_index"])
    states = np.asarray(dataset.hf_dataset[OBS_STATE])
    # The first frame, a middle frame and the last frame of episode 1.
    rows = np.flatnonzero(episode_index == 1)
    picks = [int(rows[0]), int(rows[len(rows) // 2]), int(rows[-1])]
    batch = [dataset[i] for i in picks]
    state = torch.stack([item[OBS_STATE] for item in batch])
    actions = torch.stack([item[ACTION] for item in batch])
    is_pad = torch.stack([item[f"{ACTION}_is_pad"] for item in batch])

    trajectory = build_training_trajectory(state, actions, is_pad, HORIZON)

    assert trajectory.shape == (3, HORIZON, 9)
    torch.testing.assert_close(trajectory[:, 0], state)
    goal = torch.as_tensor(states[rows[-1]])
    for sample in trajectory:
        torch.testing.assert_close(sample[-1], goal)
