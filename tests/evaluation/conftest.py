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


def _tiny_dp(directory, horizon: int, n_action_steps: int):
    """A tiny, randomly initialised `cape_dp_guidance` checkpoint (LeRobot's DiffusionPolicy with CAPE's
    guidance: 8/16-channel U-Net, 20 DDPM steps) of one chunk, saved with its processors as the DP rows load it."""
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
    from lerobot_cape.dp_guidance.modeling_cape_dp_guidance import CapeDPGuidancePolicy
    from lerobot_cape.dp_guidance.processor_cape_dp_guidance import make_cape_dp_guidance_pre_post_processors

    diffusion = DiffusionConfig(device="cpu", push_to_hub=False, horizon=horizon, n_action_steps=n_action_steps,
                                down_dims=(8, 16), diffusion_step_embed_dim=8, num_train_timesteps=20)
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    diffusion.input_features = {OBS_STATE: pose, OBS_ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(POSE_DIM,))}
    diffusion.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    config = CapeDPGuidanceConfig.from_diffusion_config(diffusion)
    workspace = {"min": np.r_[0.25, -0.45, 0.0, -np.ones(6)].astype(np.float32),
                 "max": np.r_[0.75, 0.45, 0.35, np.ones(6)].astype(np.float32)}
    stats = {ACTION: workspace, OBS_STATE: workspace, OBS_ENV_STATE: workspace}
    torch.manual_seed(0)
    CapeDPGuidancePolicy(config, dataset_stats=stats).save_pretrained(directory)
    for pipeline in make_cape_dp_guidance_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(directory)
    return directory


@pytest.fixture(scope="session")
def tiny_dp_checkpoint(tmp_path_factory):
    """A tiny DP checkpoint with chunks of 16 predicted, 4 executed actions (for settings given directly)."""
    return _tiny_dp(tmp_path_factory.mktemp("tiny_dp"), 16, 4)


@pytest.fixture(scope="session")
def tiny_dp_row_checkpoints(tmp_path_factory):
    """{DP row: a tiny DP checkpoint of that row's own chunk (`methods.METHODS`)}, for the rows run by name."""
    from lerobot_cape.evaluation.methods import METHODS

    return {row: _tiny_dp(tmp_path_factory.mktemp(f"tiny_{row.replace('+', '_')}"), METHODS[row]["horizon"],
                          METHODS[row]["n_action_steps"]) for row in ("DP", "DP+Guidance")}
