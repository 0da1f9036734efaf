"""A small RRT dataset made once per session with the real command (`main`), real planner and LeRobot."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest

from lerobot_cape.data.make_dataset import main

NUM_TRAJECTORIES = 5
SEED = 0


@pytest.fixture(scope="session")
def num_trajectories():
    return NUM_TRAJECTORIES


@pytest.fixture(scope="session")
def dataset_seed():
    return SEED


@pytest.fixture(scope="session")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets") / "rrt"
    main(["--num-trajectories", str(NUM_TRAJECTORIES), "--root", str(root), "--seed", str(SEED), "--workers", "2"])
    return root
