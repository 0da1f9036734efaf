"""Fixtures of the evaluation tests: a tiny, randomly initialised `cape` checkpoint, saved as LeRobot
loads it."""

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE, POSE_DIM
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors


@pytest.fixture(scope="session")
def tiny_cape_checkpoint(tmp_path_factory):
    """A tiny `cape` policy (8-channel U-Net, 10 diffusion steps) with workspace-sized action statistics."""
    directory = tmp_path_factory.mktemp("tiny_cape")
    config = CapeConfig(
        device="cpu", push_to_hub=False, horizon=16, history_length=4, max_demonstration_length=24,
        unet_base_dim=8, unet_dim_mults=(1, 2), context_dim=16, attention_heads=2, time_embed_dim=16,
        num_diffusion_steps=10, chi=5, delta=2, m=2,
    )
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {ACTION: {"min": np.r_[0.25, -0.45, 0.0, -np.ones(6)].astype(np.float32),
                      "max": np.r_[0.75, 0.45, 0.35, np.ones(6)].astype(np.float32)}}
    torch.manual_seed(0)
    CapePolicy(config, dataset_stats=stats).save_pretrained(directory)
    for pipeline in make_cape_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(directory)
    return directory
