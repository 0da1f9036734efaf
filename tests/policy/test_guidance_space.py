"""Where the guidance step is taken: on the normalised trajectory (MPD's convention) or in metres."""

import pytest
import torch

from lerobot_cape.policy.diffusion import PointCloud, guidance_gradient


def _step(policy, tau, cloud):
    """The guidance step -lambda * P * grad of Algorithm 1, line 4, in the normalised space."""
    denoiser = policy.model.denoiser()
    gradient = guidance_gradient(tau, policy.model.collision_cost, cloud)
    if denoiser.gradient_preconditioner is not None:
        gradient = gradient * denoiser.gradient_preconditioner
    return -policy.config.guidance_scale * gradient


def _waypoint_inside_the_sphere(policy):
    tau = torch.zeros(1, policy.config.horizon, policy.config.pose_dim)
    position = policy.model.positions_in_metres(tau)[0, 3]
    obstacle = position + torch.tensor([0.03, 0.04, 0.0])  # 0.05 m away, inside r + eps = 0.14 m
    cloud = PointCloud(points=obstacle.view(1, 1, 3), mask=torch.ones(1, 1, dtype=torch.bool))
    return tau, cloud


def test_metric_guidance_moves_a_waypoint_by_lambda_metres_away_from_the_obstacle(make_policy):
    policy = make_policy(guidance_space="metric", guidance_scale=0.02)
    tau, cloud = _waypoint_inside_the_sphere(policy)
    moved = policy.model.positions_in_metres(tau + _step(policy, tau, cloud))[0, 3]
    before = policy.model.positions_in_metres(tau)[0, 3]
    torch.testing.assert_close(moved - before, -0.02 * torch.tensor([0.6, 0.8, 0.0]), atol=1e-6, rtol=1e-4)


def test_normalized_guidance_scales_each_axis_by_the_squared_half_span(make_policy):
    policy = make_policy(guidance_space="normalized", guidance_scale=0.02)
    tau, cloud = _waypoint_inside_the_sphere(policy)
    moved = policy.model.positions_in_metres(tau + _step(policy, tau, cloud))[0, 3]
    before = policy.model.positions_in_metres(tau)[0, 3]
    half_span = (policy.model.position_high - policy.model.position_low) / 2
    expected = -0.02 * torch.tensor([0.6, 0.8, 0.0]) * half_span**2
    torch.testing.assert_close(moved - before, expected, atol=1e-6, rtol=1e-4)


def test_an_unknown_guidance_space_is_refused(make_policy):
    with pytest.raises(ValueError, match="guidance_space"):
        make_policy(guidance_space="joint")
