"""Fixtures of the DP+Guidance tests: the tiny RRT-like dataset of the policy tests, seen as Diffusion Policy reads it."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch
from policy.helpers import write_dataset  # tests/ is on sys.path (pytest prepends it for these packages)

from lerobot_cape.dp_guidance.dataset import goal_as_environment_state

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_dp_dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    write_dataset(root / "cape_tiny", episodes=6, max_frames=24)
    goal_as_environment_state(root / "cape_tiny", root / "cape_tiny_dp", "local/cape_tiny_dp")
    return root / "cape_tiny_dp"
