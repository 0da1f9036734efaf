"""The guidance inside LeRobot's DiffusionPolicy: it moves the chunk off an obstacle and changes nothing without one."""

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_cape.constants import ACTION, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
from lerobot_cape.dp_guidance.modeling_cape_dp_guidance import CapeDPGuidancePolicy

ACTION_STATS = {
    "min": np.r_[0.25, -0.45, 0.0, -np.ones(6)].astype(np.float32),
    "max": np.r_[0.75, 0.45, 0.35, np.ones(6)].astype(np.float32),
}


def _tiny_diffusion_config() -> DiffusionConfig:
    config = DiffusionConfig(
        device="cpu",
        push_to_hub=False,
        horizon=16,
        n_action_steps=8,
        down_dims=(8, 16),
        diffusion_step_embed_dim=8,
        num_train_timesteps=20,
    )
    pose = PolicyFeature(type=FeatureType.STATE, shape=(9,))
    config.input_features = {OBS_STATE: pose, OBS_ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(9,))}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(9,))}
    return config


def _guided(stock: DiffusionPolicy, **guidance) -> CapeDPGuidancePolicy:
    policy = CapeDPGuidancePolicy(
        CapeDPGuidanceConfig.from_diffusion_config(stock.config, **guidance),
        dataset_stats={ACTION: ACTION_STATS},
    )
    policy.load_state_dict(stock.state_dict(), strict=True)
    return policy.eval()


def _batch(points: torch.Tensor, mask: torch.Tensor) -> dict:
    return {
        OBS_STATE: torch.zeros(1, 2, 9),
        OBS_ENV_STATE: torch.zeros(1, 2, 9),
        OBS_POINT_CLOUD: points,
        OBS_POINT_CLOUD_MASK: mask,
    }


@pytest.fixture(scope="module")
def stock_policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    return DiffusionPolicy(_tiny_diffusion_config()).eval()


def _chunk(policy, batch, noise):
    with torch.inference_mode():
        actions = policy.predict_action_chunk(batch, noise=noise.clone())
    return actions, policy.diffusion.last_sample if hasattr(policy.diffusion, "last_sample") else None


def test_an_empty_cloud_leaves_lerobots_chunk_unchanged(stock_policy):
    noise = torch.randn(1, 16, 9, generator=torch.Generator().manual_seed(1))
    empty = _batch(torch.zeros(1, 64, 3), torch.zeros(1, 64))
    guided = _guided(stock_policy, guidance_scale=1.0, guidance_space="metric")
    torch.manual_seed(2)
    expected, _ = _chunk(stock_policy, empty, noise)
    torch.manual_seed(2)
    actions, _ = _chunk(guided, empty, noise)
    torch.testing.assert_close(actions, expected, rtol=0, atol=0)


@pytest.mark.parametrize("guidance_space", ["metric", "normalized"])
def test_an_obstacle_on_the_chunk_moves_it_away(stock_policy, guidance_space):
    noise = torch.randn(1, 16, 9, generator=torch.Generator().manual_seed(1))
    unguided = _guided(stock_policy, guidance_scale=0.0)
    torch.manual_seed(2)
    _, plan = _chunk(unguided, _batch(torch.zeros(1, 1, 3), torch.zeros(1, 1)), noise)
    positions = unguided.diffusion.unnormalize(plan)[0, :, :3]
    # Points on the middle of the unguided chunk: every one of its waypoints there is inside the sphere.
    obstacle = _batch(positions[4:12].unsqueeze(0).clone(), torch.ones(1, 8))
    guided = _guided(stock_policy, guidance_scale=1.0, guidance_space=guidance_space, chi=25)
    torch.manual_seed(2)
    _, guided_plan = _chunk(guided, obstacle, noise)
    cost = guided.diffusion.collision_cost
    cloud = guided.diffusion.point_cloud
    assert not torch.allclose(guided_plan, plan)
    assert cost(guided_plan, cloud).item() < cost(plan, cloud).item()
    assert guided.first_plan_wall_times and not guided.refinement_wall_times


def test_chi_counts_on_capes_schedule_of_25_steps():
    config = CapeDPGuidanceConfig.from_diffusion_config(_tiny_diffusion_config(), chi=5)
    assert config.guided_timesteps == 4  # 5 of 25 steps -> the last 4 of 20 timesteps
    assert CapeDPGuidanceConfig.from_diffusion_config(DiffusionConfig()).guided_timesteps == 20
    with pytest.raises(ValueError, match="guidance_space: expected one of"):
        CapeDPGuidanceConfig.from_diffusion_config(_tiny_diffusion_config(), guidance_space="joint")


def test_with_obstacle_motion_the_chunk_is_guided_against_where_the_points_will_be(stock_policy):
    guided = _guided(stock_policy, guidance_scale=1.0, guidance_space="metric", chi=25,
                     obstacle_motion="point_identity", motion_horizon_s=1.0)
    guided.reset()
    points = torch.tensor([[[0.5, 0.0, 0.1], [0.3, 0.3, 0.1]]])
    mask = torch.ones(1, 2)
    guided.observe_obstacles(_batch(points, mask))
    moved = points + torch.tensor([[[0.02, 0.0, 0.0], [0.0, 0.0, 0.0]]])  # 0.2 m/s along x, one point still
    guided.observe_obstacles(_batch(moved, mask))
    noise = torch.randn(1, 16, 9, generator=torch.Generator().manual_seed(1))
    _chunk(guided, _batch(moved, mask), noise)
    motion = guided.diffusion.point_cloud.motion
    assert motion is not None and motion.moving.tolist() == [[True, False]]
    torch.testing.assert_close(motion.velocities[0, 0], torch.tensor([0.2, 0.0, 0.0]))
    # The chunk's action j is j - (n_obs_steps - 1) periods from the observation (action 1 is now).
    cost = guided.diffusion.collision_cost
    assert cost.first_step == 1 - guided.config.n_obs_steps
    # Without obstacle_motion the policy reads no motion at all.
    static = _guided(stock_policy, guidance_scale=1.0)
    static.reset()
    static.observe_obstacles(_batch(points, mask))
    _chunk(static, _batch(moved, mask), noise)
    assert static.diffusion.point_cloud.motion is None


def test_a_moving_margin_reaches_the_chunks_motion_and_needs_obstacle_motion(stock_policy):
    guided = _guided(stock_policy, guidance_scale=1.0, guidance_space="metric", chi=25,
                     obstacle_motion="point_identity", motion_horizon_s=1.0, moving_margin=0.04)
    guided.reset()
    points, mask = torch.tensor([[[0.5, 0.0, 0.1], [0.3, 0.3, 0.1]]]), torch.ones(1, 2)
    guided.observe_obstacles(_batch(points, mask))
    moved = points + torch.tensor([[[0.02, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    guided.observe_obstacles(_batch(moved, mask))
    _chunk(guided, _batch(moved, mask), torch.randn(1, 16, 9, generator=torch.Generator().manual_seed(1)))
    assert guided.diffusion.point_cloud.motion.margin == 0.04
    with pytest.raises(ValueError, match=r"moving_margin: expected 0 with obstacle_motion 'none'.*got 0.04"):
        CapeDPGuidanceConfig.from_diffusion_config(_tiny_diffusion_config(), moving_margin=0.04)
    with pytest.raises(ValueError, match=r"moving_margin: expected metres in \[0, 1\), got 1.5"):
        CapeDPGuidanceConfig.from_diffusion_config(_tiny_diffusion_config(), obstacle_motion="point_identity",
                                                   moving_margin=1.5)


def test_with_observed_motion_the_chunk_meets_the_camera_pipelines_velocities(stock_policy):
    guided = _guided(stock_policy, guidance_scale=1.0, guidance_space="metric", chi=25,
                     obstacle_motion="observed", motion_horizon_s=1.0)
    guided.reset()
    points, mask = torch.tensor([[[0.5, 0.0, 0.1], [0.3, 0.3, 0.1]]]), torch.ones(1, 2)
    batch = {**_batch(points, mask), "observation.point_cloud_velocity": torch.tensor([[[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]]])}
    guided.observe_obstacles(batch)
    _chunk(guided, batch, torch.randn(1, 16, 9, generator=torch.Generator().manual_seed(1)))
    motion = guided.diffusion.point_cloud.motion
    assert motion.moving.tolist() == [[True, False]]
    torch.testing.assert_close(motion.velocities, batch["observation.point_cloud_velocity"])
    with pytest.raises(ValueError, match=r"observation.point_cloud_velocity: expected a tensor of shape \(1, 2, 3\)"):
        guided.observe_obstacles(_batch(points, mask))
