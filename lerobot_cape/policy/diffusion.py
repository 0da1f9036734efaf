"""The DDPM over trajectories: variance schedule, forward process, posterior mean, and Algorithm 1.

Written here instead of using diffusers' schedulers because Algorithm 1 needs to start at an intermediate
noise level and to insert a guidance step between the posterior mean and the noise, which those
schedulers do not expose.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from lerobot_cape.policy import work
from lerobot_cape.policy.motion import ObstacleMotion, space_time_coordinates, space_time_points
from lerobot_cape.policy.nearest import NearestPointIndex


def exponential_beta_schedule(num_diffusion_steps: int, beta_start: float, beta_end: float) -> Tensor:
    """MPD's exponential variance schedule: beta grows geometrically from beta_start to beta_end."""
    x = torch.linspace(0, num_diffusion_steps, num_diffusion_steps, dtype=torch.float64)
    rate = math.log(beta_end / beta_start) / num_diffusion_steps
    return beta_start * torch.exp(rate * x)


class DiffusionSchedule(nn.Module):
    """(alpha_t, alpha_bar_t, sigma_t) for t = 1..T, as buffers indexed by t (entry 0 is t = 0).

    sigma_t^2 is the DDPM posterior variance beta_t (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t), so sigma_1 = 0.
    The buffers are not persistent: they follow the config, not the checkpoint.
    """

    def __init__(self, num_diffusion_steps: int, beta_start: float, beta_end: float, max_beta: float):
        super().__init__()
        self.num_diffusion_steps = num_diffusion_steps
        betas = exponential_beta_schedule(num_diffusion_steps, beta_start, beta_end).clamp(max=max_beta)
        betas = torch.cat([torch.zeros(1, dtype=torch.float64), betas])
        alphas = 1.0 - betas
        alphas_bar = torch.cumprod(alphas, dim=0)
        alphas_bar_prev = torch.cat([torch.ones(1, dtype=torch.float64), alphas_bar[:-1]])
        posterior_variance = betas * (1.0 - alphas_bar_prev) / (1.0 - alphas_bar).clamp(min=1e-20)
        buffers = {
            "betas": betas,
            "alphas": alphas,
            "alphas_bar": alphas_bar,
            "alphas_bar_prev": alphas_bar_prev,
            "sigmas": posterior_variance.sqrt(),
            # Coefficients of the posterior mean, precomputed: planning is latency-bound at batch 1.
            "sqrt_alphas_bar": alphas_bar.sqrt(),
            "sqrt_one_minus_alphas_bar": (1.0 - alphas_bar).sqrt(),
            "coef_tau_0": betas * alphas_bar_prev.sqrt() / (1.0 - alphas_bar).clamp(min=1e-20),
            "coef_tau_t": (1.0 - alphas_bar_prev) * alphas.sqrt() / (1.0 - alphas_bar).clamp(min=1e-20),
        }
        for name, value in buffers.items():
            self.register_buffer(name, value.float(), persistent=False)

    def q_sample(self, tau_0: Tensor, t: Tensor | int, noise: Tensor) -> Tensor:
        """Forward process q(tau_t | tau_0) = N(sqrt(alpha_bar_t) tau_0, (1 - alpha_bar_t) I)."""
        signal = self._at(self.sqrt_alphas_bar, t, tau_0)
        return signal * tau_0 + self._at(self.sqrt_one_minus_alphas_bar, t, tau_0) * noise

    def posterior_mean(self, tau_t: Tensor, t: int, epsilon: Tensor, clip_denoised: bool) -> Tensor:
        """mu_t of the paper's Background equation, written through the implied clean trajectory.

        Without clipping this equals 1/sqrt(alpha_t) (tau_t - (1-alpha_t)/sqrt(1-alpha_bar_t) eps); with
        clipping (MPD's default) the implied tau_0 is first clipped to the normalised data range [-1, 1],
        which keeps the first steps (alpha_T close to 0) bounded.
        """
        tau_0 = (tau_t - self.sqrt_one_minus_alphas_bar[t] * epsilon) / self.sqrt_alphas_bar[t]
        if clip_denoised:
            tau_0 = tau_0.clamp(-1.0, 1.0)
        return self.coef_tau_0[t] * tau_0 + self.coef_tau_t[t] * tau_t

    @staticmethod
    def _at(values: Tensor, t: Tensor | int, like: Tensor) -> Tensor:
        if isinstance(t, int):
            return values[t]
        return values[t].view(-1, *([1] * (like.dim() - 1)))


@dataclass
class TaskContext:
    """The task context O in the normalised space: start s_s, goal s_g, the last H states (oldest first)."""

    start: Tensor  # (B, d)
    goal: Tensor  # (B, d)
    history: Tensor  # (B, H, d)
    # What the network computed from O alone (`CapeModel.condition`: the context tokens' keys and values),
    # once per denoising call for its steps to share; None: the network computes it at every evaluation.
    network_context: object | None = field(default=None, repr=False, compare=False)


@dataclass
class PointCloud:
    """Obstacle points in metres, world frame, with a mask of the real ones (padding rows are ignored).

    `index` answers nearest-point queries; it is built on first use and kept with the cloud, so every
    query against one observation shares it. `arm_joints` are the arm's joint angles at the same
    observation, for full-body guidance; `arm_paths` keeps its link spheres along the plans it was asked
    about (`collision_cost.ArmLinkSpheres`), shared like the index.
    """

    points: Tensor  # (B, P, 3)
    mask: Tensor  # (B, P) bool
    index: NearestPointIndex | None = field(default=None, repr=False, compare=False)
    arm_joints: Tensor | None = None  # (B, 7) rad
    arm_paths: dict = field(default_factory=dict, repr=False, compare=False)
    # The moving points and their velocities (`policy.motion`, obstacle_motion): None, every point static.
    motion: ObstacleMotion | None = field(default=None, repr=False, compare=False)
    # The clouds made from `motion` (its static part, its space-time cloud), each with its own index.
    ahead: dict = field(default_factory=dict, repr=False, compare=False)
    # (cloud, k): this cloud is that one with each row repeated k times, whose time-indexed parts it repeats.
    repeat_of: tuple | None = field(default=None, repr=False, compare=False)
    # Whether any row has a real point, and every row, each read once from the mask (a host synchronisation
    # on a GPU), not at every cost evaluation.
    real_points: bool | None = field(default=None, repr=False, compare=False)
    real_points_in_every_row: bool | None = field(default=None, repr=False, compare=False)

    def nearest_index(self) -> NearestPointIndex:
        if self.index is None:
            self.index = NearestPointIndex(self.points, self.mask)
        return self.index

    def has_real_points(self) -> bool:
        if self.real_points is None:
            self.real_points = bool(self.mask.any())
        return self.real_points

    def has_real_points_in_every_row(self) -> bool:
        if self.real_points_in_every_row is None:
            self.real_points_in_every_row = bool(self.mask.any(dim=1).all())
        return self.real_points_in_every_row

    def space_time(self) -> PointCloud:
        """The moving points at every whole period ahead, as one cloud in space-time (`policy.motion`)."""
        if "space_time" not in self.ahead:
            self.ahead["space_time"] = self._part(
                lambda cloud: PointCloud(*space_time_points(cloud.motion, cloud.points, cloud.mask)),
                lambda cloud: cloud.space_time())
        return self.ahead["space_time"]

    def space_time_coordinates(self) -> Tensor:
        """(K + 1,) the time coordinates of `space_time`'s periods 0..K."""
        return space_time_coordinates(self.motion)

    def static_part(self) -> PointCloud:
        """The cloud without its moving points."""
        if "static" not in self.ahead:
            self.ahead["static"] = self._part(
                lambda cloud: PointCloud(cloud.points, cloud.mask.bool() & ~cloud.motion.moving),
                lambda cloud: cloud.static_part())
        return self.ahead["static"]

    def _part(self, make, of_original) -> PointCloud:
        """A part of this cloud: made, or for a repeated cloud the original's part repeated (sharing its trees)."""
        if self.repeat_of is None:
            return make(self)
        original, k = self.repeat_of
        part = of_original(original)
        return PointCloud(part.points.repeat_interleave(k, dim=0), part.mask.repeat_interleave(k, dim=0),
                          index=part.nearest_index().repeated(k))

    def same_points(self, points: Tensor, mask: Tensor, **kwargs) -> PointCloud:
        """Another view of this observation's cloud (`points`, `mask`: these, copied or repeated), sharing
        what was read from its mask (read now if not yet); `kwargs` are the other fields."""
        return PointCloud(points, mask, real_points=self.has_real_points(),
                          real_points_in_every_row=self.has_real_points_in_every_row(), **kwargs)


EpsModel = Callable[[Tensor, int, TaskContext], Tensor]
GuidanceCost = Callable[[Tensor, PointCloud], Tensor]


def clamp_boundary(tau: Tensor, start: Tensor, goal: Tensor | None, committed: Tensor | None = None) -> Tensor:
    """Enforce the boundary constraints: tau[0] = s_s and, unless `goal` is None, tau[N-1] = s_g.

    `committed` (B, d, dim): waypoints 1..d are clamped too, like the start (the committed prefix of
    real-time chunking, which the robot executes whatever the rest of the plan becomes).
    """
    tau = tau.clone()
    tau[:, 0] = start
    if committed is not None:
        tau[:, 1 : 1 + committed.shape[1]] = committed
    if goal is not None:
        tau[:, -1] = goal
    return tau


def guidance_gradient(mu: Tensor, cost: GuidanceCost, point_cloud: PointCloud) -> Tensor:
    """grad of the cost at tau_{t-1} = mu_t w.r.t. the normalised trajectory, by autograd."""
    # lerobot-eval calls select_action under torch.inference_mode, where autograd is off entirely.
    with torch.inference_mode(False), torch.enable_grad():
        tau = mu.detach().clone().requires_grad_(True)
        # Tensors made under inference mode cannot be saved for backward: work on copies.
        cloud = point_cloud.same_points(point_cloud.points.clone(), point_cloud.mask.clone(),
                                        index=point_cloud.nearest_index(), arm_joints=point_cloud.arm_joints,
                                        arm_paths=point_cloud.arm_paths, motion=point_cloud.motion,
                                        ahead=point_cloud.ahead, repeat_of=point_cloud.repeat_of)
        (gradient,) = torch.autograd.grad(cost(tau, cloud).sum(), tau)
    work.count("cost_gradients")
    return gradient


def guided_denoising(
    tau_t: Tensor,
    t: int,
    chi: int,
    context: TaskContext,
    eps_model: EpsModel,
    point_cloud: PointCloud,
    cost: GuidanceCost,
    guidance_scale: float,
    schedule: DiffusionSchedule,
    clamp_goal: bool = True,
    clip_denoised: bool = True,
    gradient_preconditioner: Tensor | None = None,
    committed: Tensor | None = None,
    condition: Callable[[TaskContext], TaskContext] | None = None,
) -> Tensor:
    """Algorithm 1 (Guided Denoising for Motion Planning): tau_t at noise level t -> tau_0.

    `clamp_goal=False` clamps the start only (the DP+Guidance baseline, where the goal is conditioning).
    `committed` (B, d, dim) clamps waypoints 1..d as the start is clamped (see `clamp_boundary`).
    `gradient_preconditioner` (d,) multiplies the gradient per pose dimension before the step (see
    `CapeConfig.guidance_space`); None takes the gradient w.r.t. the normalised trajectory as it is.
    `condition` (O -> O with its `network_context`) does once per call the network's work that depends on O
    alone (`CapeModel.condition`), which eps_model then reuses at every step; None: eps_model does it all.
    """
    goal = context.goal if clamp_goal else None
    with torch.no_grad():
        network_context = condition(context) if condition is not None else context
    tau = clamp_boundary(tau_t, context.start, goal, committed)  # Algorithm 2, line 4, for any starting level
    for step in range(t, 0, -1):
        with torch.no_grad():
            epsilon = eps_model(tau, step, network_context)
        work.count_network_pass(tau.shape[0])
        mu = schedule.posterior_mean(tau, step, epsilon, clip_denoised)  # line 2, the Background equation
        noise = schedule.sigmas[step] * torch.randn_like(mu) if step > 1 else torch.zeros_like(mu)
        if step <= chi and guidance_scale > 0:  # line 3
            gradient = guidance_gradient(mu, cost, point_cloud)
            if gradient_preconditioner is not None:
                gradient = gradient * gradient_preconditioner
            g = -guidance_scale * gradient  # line 4
            tau = mu + g + noise  # line 5, the guidance equation
        else:
            tau = mu + noise
        tau = clamp_boundary(tau, context.start, goal, committed)  # line 6
    return tau
