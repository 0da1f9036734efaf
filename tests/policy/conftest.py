"""Fixtures of the policy tests: a tiny real LeRobotDataset on disk and tiny seeded policies."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.policy.modeling_cape import CapePolicy

from .helpers import tiny_config, write_dataset

# The 2 cores are shared: with more than one intra-op thread, tiny tensors spend their time spin-waiting.
torch.set_num_threads(1)

@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "cape_tiny"
    write_dataset(root, episodes=6, max_frames=24)
    return root


@pytest.fixture(scope="session")
def tiny_dataset_stats(tiny_dataset_root):
    return LeRobotDataset("local/cape_tiny", root=tiny_dataset_root).meta.stats


@pytest.fixture
def make_policy(tiny_dataset_stats):
    """A randomly initialised tiny policy with the tiny dataset's statistics (seeded)."""

    def _make(**overrides) -> CapePolicy:
        torch.manual_seed(0)
        return CapePolicy(tiny_config(**overrides), dataset_stats=tiny_dataset_stats).eval()

    return _make
