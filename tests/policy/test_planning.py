"""The CAPE refinement prior: the unexecuted rest of the plan, from the current state to the goal."""

import pytest
import torch

from lerobot_cape.policy.diffusion import DiffusionSchedule, PointCloud, TaskContext
from lerobot_cape.policy.planning import GuidedDenoiser, prior_seeded_refinement

N, M = 8, 2


def _zero_noise_predictor(tau, t, context):
    return torch.zeros_like(tau)


def _refine(prior_resampling: str) -> tuple[torch.Tensor, TaskContext]:
    # With epsilon = 0 and delta = 1, one denoising step returns the prior up to the level-1 noise (std 0.01).
    denoiser = GuidedDenoiser(
        eps_model=_zero_noise_predictor, cost=lambda tau, cloud: tau.sum(dim=(1, 2)) * 0,
        schedule=DiffusionSchedule(25, 1e-4, 1.0, 0.999), chi=0, guidance_scale=0.0, clip_denoised=False,
    )
    tau_0 = torch.linspace(-0.8, 0.8, N).view(1, N, 1).repeat(1, 1, 9)  # a straight plan, spacing 0.2286
    context = TaskContext(start=tau_0[:, M] + 0.01, goal=tau_0[:, -1], history=tau_0[:, :4])
    cloud = PointCloud(torch.zeros(1, 0, 3), torch.zeros(1, 0, dtype=torch.bool))
    torch.manual_seed(0)
    return prior_seeded_refinement(denoiser, tau_0, M, 1, context, cloud, prior_resampling), context


@pytest.mark.parametrize("prior_resampling", ["interpolate", "pad"])
def test_the_refined_plan_runs_from_the_current_state_to_the_goal(prior_resampling):
    tau, context = _refine(prior_resampling)
    torch.testing.assert_close(tau[:, 0], context.start)
    torch.testing.assert_close(tau[:, -1], context.goal)


def test_interpolated_prior_stretches_the_rest_over_all_waypoints():
    tau, _ = _refine("interpolate")
    spacing = tau[0, 1:, 0] - tau[0, :-1, 0]
    assert torch.all((spacing - spacing.mean()).abs() < 0.05)
    assert spacing.mean() < 0.2286 * (N - 1 - M) / (N - 1) + 0.02


def test_padded_prior_keeps_the_spacing_and_repeats_the_goal():
    tau, context = _refine("pad")
    spacing = tau[0, 1 : N - M, 0] - tau[0, : N - M - 1, 0]
    torch.testing.assert_close(spacing, torch.full_like(spacing, 0.2286), atol=0.05, rtol=0)
    torch.testing.assert_close(tau[0, N - M - 1 :, 0], context.goal[0, 0].expand(M + 1), atol=0.05, rtol=0)
