"""The DDPM schedule, forward process and Algorithm 1 behave as the paper's equations."""

import torch

from lerobot_cape.policy.diffusion import (
    DiffusionSchedule,
    PointCloud,
    TaskContext,
    exponential_beta_schedule,
    guided_denoising,
)

T = 25


def _schedule() -> DiffusionSchedule:
    return DiffusionSchedule(T, beta_start=1e-4, beta_end=1.0, max_beta=0.999)


def test_exponential_schedule_grows_geometrically_from_beta_start_to_beta_end():
    betas = exponential_beta_schedule(T, 1e-4, 1.0)
    assert betas[0] == torch.tensor(1e-4, dtype=torch.float64)
    torch.testing.assert_close(betas[-1], torch.tensor(1.0, dtype=torch.float64))
    ratios = betas[1:] / betas[:-1]
    torch.testing.assert_close(ratios, ratios[0].expand_as(ratios))


def test_schedule_is_finite_with_no_noise_at_the_last_step_and_almost_pure_noise_at_T():
    schedule = _schedule()
    for buffer in (schedule.alphas, schedule.alphas_bar, schedule.sigmas):
        assert torch.isfinite(buffer).all()
    assert schedule.sigmas[1] == 0
    assert schedule.alphas_bar[T] < 1e-3


def test_posterior_mean_without_clipping_is_the_papers_epsilon_formula():
    schedule = _schedule()
    tau_t, eps = torch.randn(2, 8, 9), torch.randn(2, 8, 9)
    for t in (1, 2, 5, T):
        alpha, alpha_bar = schedule.alphas[t], schedule.alphas_bar[t]
        paper = (tau_t - (1 - alpha) / (1 - alpha_bar).sqrt() * eps) / alpha.sqrt()
        torch.testing.assert_close(schedule.posterior_mean(tau_t, t, eps, clip_denoised=False), paper,
                                   rtol=1e-3, atol=1e-3)  # float32, amplified by 1/sqrt(alpha_bar_T)


def test_forward_process_keeps_the_trajectory_at_low_noise_levels():
    schedule = _schedule()
    tau_0 = torch.rand(1, 8, 9)
    tau_delta = schedule.q_sample(tau_0, 2, torch.randn_like(tau_0))
    assert (tau_delta - tau_0).abs().max() < 0.1


def _constant_model(calls: list):
    def eps_model(tau, t, context):
        calls.append(t)
        return torch.zeros_like(tau)

    return eps_model


def _context(batch: int = 2) -> TaskContext:
    return TaskContext(start=-torch.ones(batch, 9) * 0.5, goal=torch.ones(batch, 9) * 0.5,
                       history=torch.zeros(batch, 4, 9))


def _no_cost(tau, cloud):
    return tau.sum(dim=(1, 2)) * 0.0


def test_guided_denoising_runs_from_t_down_to_1_and_clamps_start_and_goal():
    calls = []
    context = _context()
    cloud = PointCloud(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool))
    tau = guided_denoising(torch.randn(2, 8, 9), 7, 5, context, _constant_model(calls), cloud, _no_cost, 0.2,
                           _schedule())
    assert calls == [7, 6, 5, 4, 3, 2, 1]
    torch.testing.assert_close(tau[:, 0], context.start)
    torch.testing.assert_close(tau[:, -1], context.goal)


def test_guided_denoising_without_goal_clamp_leaves_the_last_waypoint_free():
    context = _context()
    cloud = PointCloud(torch.zeros(2, 0, 3), torch.zeros(2, 0, dtype=torch.bool))
    tau = guided_denoising(torch.randn(2, 8, 9), T, 5, context, _constant_model([]), cloud, _no_cost, 0.2,
                           _schedule(), clamp_goal=False)
    torch.testing.assert_close(tau[:, 0], context.start)
    assert not torch.allclose(tau[:, -1], context.goal)


def test_guidance_is_applied_only_from_step_chi_down():
    guided_steps = []
    schedule = _schedule()

    def recording_cost(tau, cloud):
        guided_steps.append(len(guided_steps))
        return tau.sum(dim=(1, 2))

    cloud = PointCloud(torch.zeros(2, 1, 3), torch.ones(2, 1, dtype=torch.bool))
    guided_denoising(torch.randn(2, 8, 9), 10, 3, _context(), _constant_model([]), cloud, recording_cost, 0.2,
                     schedule)
    assert len(guided_steps) == 3


def test_guidance_step_is_minus_lambda_times_the_cost_gradient_at_the_posterior_mean():
    schedule = _schedule()
    context = _context(1)
    tau_1 = torch.randn(1, 8, 9)
    cloud = PointCloud(torch.zeros(1, 1, 3), torch.ones(1, 1, dtype=torch.bool))

    def linear_cost(tau, cloud):  # gradient 1 everywhere
        return tau.sum(dim=(1, 2))

    unguided = guided_denoising(tau_1, 1, 0, context, _constant_model([]), cloud, linear_cost, 0.3, schedule)
    guided = guided_denoising(tau_1, 1, 1, context, _constant_model([]), cloud, linear_cost, 0.3, schedule)
    torch.testing.assert_close(guided[:, 1:-1], unguided[:, 1:-1] - 0.3)
