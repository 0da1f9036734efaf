"""Algorithm 2 (the CAPE loop) and the three baselines, driven one executed waypoint at a time.

The while-loop of Algorithm 2 is the environment rollout (LeRobot calls `select_action` once per step), so
each planner keeps the current plan tau_0 and hands out its waypoints; it (re)plans when a prefix of m
waypoints has been executed. Waypoint 0 of every plan is the current state, the executed targets are
waypoints 1..m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot_cape.policy.diffusion import (
    DiffusionSchedule,
    EpsModel,
    GuidanceCost,
    PointCloud,
    TaskContext,
    guided_denoising,
)
from lerobot_cape.policy.trajectory import linear_interpolate, resample_to_horizon


@dataclass
class GuidedDenoiser:
    """Algorithm 1 with everything fixed for a rollout except the starting trajectory and noise level."""

    eps_model: EpsModel
    cost: GuidanceCost
    schedule: DiffusionSchedule
    chi: int
    guidance_scale: float
    clip_denoised: bool
    gradient_preconditioner: Tensor | None = None

    def __call__(
        self, tau_t: Tensor, t: int, context: TaskContext, point_cloud: PointCloud, clamp_goal: bool = True
    ) -> Tensor:
        return guided_denoising(
            tau_t, t, self.chi, context, self.eps_model, point_cloud, self.cost, self.guidance_scale,
            self.schedule, clamp_goal=clamp_goal, clip_denoised=self.clip_denoised,
            gradient_preconditioner=self.gradient_preconditioner,
        )


def initial_planning(
    denoiser: GuidedDenoiser, context: TaskContext, point_cloud: PointCloud, horizon: int, clamp_goal: bool = True
) -> Tensor:
    """Algorithm 2, lines 4-6: tau_T ~ N(0, I) with the boundary set, then T guided denoising steps."""
    tau_T = torch.randn(context.start.shape[0], horizon, context.start.shape[-1], device=context.start.device)
    return denoiser(tau_T, denoiser.schedule.num_diffusion_steps, context, point_cloud, clamp_goal=clamp_goal)


def prior_seeded_refinement(
    denoiser: GuidedDenoiser,
    tau_0: Tensor,
    m: int,
    delta: int,
    context: TaskContext,
    point_cloud: PointCloud,
    prior_resampling: str = "interpolate",
) -> Tensor:
    """Algorithm 2, lines 9-12: re-noise the unexecuted rest of tau_0 to level delta and denoise from there.

    `context` is the updated O' (its start is the current state s_s'); waypoints 1..m of tau_0 were executed.
    `prior_resampling` makes the N - m points (s_s', rest, s_g') N waypoints again: "interpolate" is the
    paper's LinearInterpolate (stretched by index), "pad" the training normalisation (end-padded with s_g',
    which keeps the waypoint spacing).
    """
    horizon = tau_0.shape[1]
    rest = tau_0[:, m + 1 : horizon - 1]
    points = torch.cat([context.start.unsqueeze(1), rest, context.goal.unsqueeze(1)], dim=1)
    if prior_resampling == "pad":
        lengths = torch.full((points.shape[0],), points.shape[1], device=points.device)
        tau_tilde_0 = resample_to_horizon(points, lengths, horizon)
    else:
        tau_tilde_0 = linear_interpolate(points, horizon)
    tau_tilde_delta = denoiser.schedule.q_sample(tau_tilde_0, delta, torch.randn_like(tau_tilde_0))
    return denoiser(tau_tilde_delta, delta, context, point_cloud)


@dataclass
class RecedingHorizonPlanner:
    """The plan a rollout follows and when it is replaced, for one of the four methods.

    Attributes:
        method: "cape", "mpd", "mpd_refine" or "dp_guidance" (see `CapeConfig`).
        tau_0: the current plan (B, N, d) in the normalised space, None before the first plan.
        first_plan_wall_times / refinement_wall_times: seconds per planning call (one batched pass of
            Algorithm 1 over all environments), first plans and re-plans apart.
    """

    method: str
    denoiser: GuidedDenoiser
    horizon: int
    m: int
    delta: int
    prior_resampling: str = "interpolate"
    tau_0: Tensor | None = None
    next_waypoint: int = 1
    first_plan_wall_times: list[float] = field(default_factory=list)
    refinement_wall_times: list[float] = field(default_factory=list)

    @property
    def needs_first_plan(self) -> bool:
        return self.tau_0 is None

    def next_target(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        """The next waypoint to execute (B, d), planning or refining first when the prefix is used up."""
        if self.tau_0 is None:
            self.tau_0 = self._timed(self.first_plan_wall_times, self._first_plan, context, point_cloud)
            self.next_waypoint = 1
        elif self.next_waypoint > self.m and self.method != "mpd":
            self.tau_0 = self._timed(self.refinement_wall_times, self._replan, context, point_cloud)
            self.next_waypoint = 1
        target = self.tau_0[:, min(self.next_waypoint, self.horizon - 1)]
        self.next_waypoint += 1
        return target

    def _first_plan(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        return initial_planning(
            self.denoiser, context, point_cloud, self.horizon, clamp_goal=self.method != "dp_guidance"
        )

    def _replan(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        if self.method == "cape":
            return prior_seeded_refinement(
                self.denoiser, self.tau_0, self.m, self.delta, context, point_cloud, self.prior_resampling
            )
        return initial_planning(
            self.denoiser, context, point_cloud, self.horizon, clamp_goal=self.method != "dp_guidance"
        )

    @staticmethod
    def _timed(record: list[float], plan, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        begin = time.perf_counter()
        tau_0 = plan(context, point_cloud)
        record.append(time.perf_counter() - begin)
        return tau_0
