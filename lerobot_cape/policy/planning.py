"""Algorithm 2 (the CAPE loop) and the three baselines, driven one executed waypoint at a time.

The while-loop of Algorithm 2 is the environment rollout (LeRobot calls `select_action` once per step), so
each planner keeps the current plan tau_0 and hands out its waypoints; it (re)plans when a prefix of m
waypoints has been executed. Waypoint 0 of every plan is the current state, the executed targets are
waypoints 1..m.

Beyond the paper (its Conclusion leaves "how to determine prior quality" open): a prior-quality check
after each plan (`PriorQualityCheck`) and, when it fires, an escalation ladder of batched candidates,
re-noised priors at higher levels first, then fresh plans from noise (`RecedingHorizonPlanner`).

Real-time chunking (LeRobot's `--inference.type=rtc`, `RecedingHorizonPlanner.next_chunk`): the robot
keeps executing the previous plan while the next one is computed, so the next plan's first d waypoints
are committed (`CommittedPrefix`). They are clamped like the start, the committed-prefix inpainting of
Real-Time Chunking (Black, Galliker, Levine 2025); CAPE refines the rest of its prior from the committed
prefix's end (`refine_with_committed_prefix`), the other planners plan it from noise.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from lerobot_cape.policy.collision_cost import SphereCollisionCost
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
    # O -> O with the network's work on O alone done, once per call (see `guided_denoising`).
    condition: Callable[[TaskContext], TaskContext] | None = None

    def __call__(
        self,
        tau_t: Tensor,
        t: int,
        context: TaskContext,
        point_cloud: PointCloud,
        clamp_goal: bool = True,
        committed: Tensor | None = None,
    ) -> Tensor:
        return guided_denoising(
            tau_t, t, self.chi, context, self.eps_model, point_cloud, self.cost, self.guidance_scale,
            self.schedule, clamp_goal=clamp_goal, clip_denoised=self.clip_denoised,
            gradient_preconditioner=self.gradient_preconditioner, committed=committed, condition=self.condition,
        )


def initial_planning(
    denoiser: GuidedDenoiser,
    context: TaskContext,
    point_cloud: PointCloud,
    horizon: int,
    clamp_goal: bool = True,
    committed: Tensor | None = None,
) -> Tensor:
    """Algorithm 2, lines 4-6: tau_T ~ N(0, I) with the boundary set, then T guided denoising steps.

    `committed` (B, d, dim): waypoints 1..d clamped as well (a plan from noise under real-time chunking).
    """
    tau_T = torch.randn(context.start.shape[0], horizon, context.start.shape[-1], device=context.start.device)
    return denoiser(tau_T, denoiser.schedule.num_diffusion_steps, context, point_cloud, clamp_goal=clamp_goal,
                    committed=committed)


def prior_seeded_refinement(
    denoiser: GuidedDenoiser,
    tau_0: Tensor,
    m: int,
    delta: int,
    context: TaskContext,
    point_cloud: PointCloud,
    prior_resampling: str = "pad",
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
class CommittedPrefix:
    """Real-time chunking's committed prefix: waypoints 1..d of the next plan, which the robot executes
    while the plan is computed, and the prior the CAPE refinement starts from.

    Attributes:
        waypoints: (B, d, dim) normalised, d >= 0; clamped in every plan like the start.
        prior: (B, N, dim) tau_tilde_0 of Algorithm 2 with the committed waypoints in place: the start,
            the committed waypoints, then the previous plan's rest resampled from the committed prefix's
            end to the goal (`committed_prior`); None where there is no previous plan (plan from noise).
    """

    waypoints: Tensor
    prior: Tensor | None = None

    @property
    def length(self) -> int:
        return self.waypoints.shape[1]

    def repeated(self, k: int) -> CommittedPrefix:
        """Each environment's prefix repeated k times (rows b*k .. b*k+k-1), as `repeat_candidates`."""
        prior = None if self.prior is None else self.prior.repeat_interleave(k, dim=0)
        return CommittedPrefix(self.waypoints.repeat_interleave(k, dim=0), prior)


def committed_prior(
    start: Tensor, committed: Tensor, rest: Tensor, goal: Tensor, horizon: int, prior_resampling: str = "pad"
) -> Tensor:
    """tau_tilde_0 (N, dim) for one environment: [s_s', committed (d), resampled tail], the tail being the
    points (end of the committed prefix, rest, s_g') brought to N - d waypoints as Algorithm 2 brings its
    (s_s', rest, s_g') to N (`prior_resampling`, see `prior_seeded_refinement`). With d = 0 this is
    Algorithm 2's prior; the committed waypoints are never moved by the resampling.

    Args:
        start: (dim,) s_s', the current state. committed: (d, dim). rest: (R, dim) the previous plan's
        waypoints after the committed ones, the goal excluded (R may be 0). goal: (dim,) s_g'.
    """
    d = committed.shape[0]
    anchor = committed[-1:] if d else start.unsqueeze(0)
    points = torch.cat([anchor, rest, goal.unsqueeze(0)]).unsqueeze(0)
    if prior_resampling == "pad":
        tail = resample_to_horizon(points, torch.tensor([points.shape[1]], device=points.device), horizon - d)
    else:
        tail = linear_interpolate(points, horizon - d)
    return torch.cat([start.unsqueeze(0), committed, tail[0, 1:]])


def refine_with_committed_prefix(
    denoiser: GuidedDenoiser, prefix: CommittedPrefix, delta: int, context: TaskContext, point_cloud: PointCloud
) -> Tensor:
    """Algorithm 2, lines 9-12, with a committed prefix: tau_tilde_0 (`prefix.prior`: the start and the
    committed waypoints, then the previous plan's rest from the prefix's end to the goal) is re-noised to
    level delta and denoised with guidance, the start, the committed waypoints and the goal clamped at
    every step (committed-prefix inpainting, Real-Time Chunking). d = 0 is Algorithm 2's refinement."""
    tau_tilde_0 = prefix.prior
    tau_tilde_delta = denoiser.schedule.q_sample(tau_tilde_0, delta, torch.randn_like(tau_tilde_0))
    return denoiser(tau_tilde_delta, delta, context, point_cloud, committed=prefix.waypoints)


def without_padding(rows: Tensor) -> Tensor:
    """(T, d) -> its rows up to the last one that is not all zero: LeRobot's RTC engine pads the left-over
    chunk with zero rows, and a plan's waypoint is never exactly the middle of every normalised range."""
    real = rows.ne(0).any(dim=-1).nonzero()
    return rows[: int(real.max()) + 1] if len(real) else rows[:0]


def offset_in(chunk: Tensor, rows: Tensor) -> int | None:
    """The first j with chunk[j : j + len(rows)] == rows exactly (LeRobot's queue keeps exact copies of a
    returned chunk), None if there is none or `rows` is empty."""
    if not len(rows):
        return None
    for j in range(len(chunk) - len(rows) + 1):
        if torch.equal(chunk[j : j + len(rows)], rows):
            return j
    return None


def executed_before(chunk: Tensor, rows: Tensor) -> int | None:
    """How many of `chunk`'s waypoints were executed before `rows`, the not yet executed rest of it that
    LeRobot's queue hands back (padding removed, maybe cut short): where `rows` end the chunk, the start of
    that suffix (a plan's tail repeats its goal, so the first match could start too early), else the start
    of the first slice equal to `rows`; None if `rows` is empty or no slice of `chunk`."""
    if 0 < len(rows) <= len(chunk) and torch.equal(chunk[len(chunk) - len(rows) :], rows):
        return len(chunk) - len(rows)
    return offset_in(chunk, rows)


def repeat_cloud(point_cloud: PointCloud, k: int) -> PointCloud:
    """Each environment's cloud repeated k times (rows b*k .. b*k+k-1)."""
    joints = point_cloud.arm_joints
    return point_cloud.same_points(point_cloud.points.repeat_interleave(k, dim=0),
                                   point_cloud.mask.repeat_interleave(k, dim=0),
                                   index=point_cloud.nearest_index().repeated(k),
                                   arm_joints=None if joints is None else joints.repeat_interleave(k, dim=0),
                                   motion=None if point_cloud.motion is None else point_cloud.motion.repeated(k),
                                   repeat_of=None if point_cloud.motion is None else (point_cloud, k))


def repeat_candidates(context: TaskContext, point_cloud: PointCloud, k: int) -> tuple[TaskContext, PointCloud]:
    """Each environment's context and cloud repeated k times, for one batched call over its k candidates."""
    start, goal, history = (x.repeat_interleave(k, dim=0) for x in (context.start, context.goal, context.history))
    return TaskContext(start=start, goal=goal, history=history), repeat_cloud(point_cloud, k)


@dataclass
class PriorQualityCheck:
    """Is a plan, from the current state over its next waypoints, still in collision?

    The plan is unnormalised and sampled along its segments (not only at its waypoints: the controller
    moves along the segments, and a refined plan whose waypoints straddle an obstacle passes through
    it), and the end-effector geometry of the guidance cost (grown by `margin`, not by the guidance's
    safety margin) is placed at every sample. The check fires where any sphere still overlaps the cloud
    within the first `waypoints` segments: a prior that is fine (a clear prefix, or one that
    guidance keeps at least its safety margin away) does not fire, and a collision further ahead is
    left to the later refinements, which will see it with a fresher cloud.

    Attributes:
        cost: the guidance cost, whose spheres (`penetration`) are used.
        poses_in_world: normalised trajectory (B, N, d) -> world poses (B, N, 9).
        waypoints: segments checked from waypoint 0 (the current state).
        points_per_segment: samples per segment (its start included, its end the next one's start).
        margin: metres added to every sphere's radius for the check.
    """

    cost: SphereCollisionCost
    poses_in_world: Callable[[Tensor], Tensor]
    waypoints: int
    points_per_segment: int
    margin: float

    def along_segments(self, tau: Tensor, segments: int) -> Tensor:
        """World poses (B, segments * points_per_segment + 1, 9) along the first `segments` segments."""
        poses = self.poses_in_world(tau[:, : segments + 1])
        return linear_interpolate(poses, segments * self.points_per_segment + 1)

    def penetration(self, tau: Tensor, point_cloud: PointCloud, segments: int) -> list[Tensor]:
        """(B, M, S) overlaps (m) of the end-effector's spheres at the M samples along the first `segments`
        segments, and with `arm_links` those of the link spheres along the segments that have links."""
        samples = self.along_segments(tau, segments)
        overlaps = [self.cost.penetration(samples, point_cloud, self.margin, self.points_per_segment)]
        if self.cost.arm is not None:
            overlaps.append(self.cost.arm_penetration(self.poses_in_world(tau), point_cloud, self.margin, segments,
                                                      self.points_per_segment))
        return overlaps

    def prefix_penetration(self, tau: Tensor, point_cloud: PointCloud, committed: int = 0) -> Tensor:
        """(B,) the deepest overlap (m) of the spheres with the cloud along the checked prefix.

        `committed`: segments the robot executes whatever the plan (a committed prefix): the checked
        `waypoints` segments start after them, since no plan could change them.
        """
        overlaps = self.penetration(tau, point_cloud, min(committed + self.waypoints, tau.shape[1] - 1))
        first = committed * self.points_per_segment
        return torch.stack([
            overlap[:, first:].amax(dim=(1, 2)) if overlap.shape[1] > first else overlap.new_zeros(len(overlap))
            for overlap in overlaps
        ]).amax(dim=0)

    def fires(self, tau: Tensor, point_cloud: PointCloud, committed: int = 0) -> Tensor:
        """(B,) True where the plan's next prefix (after `committed` segments) is still in collision."""
        return self.prefix_penetration(tau, point_cloud, committed) > 0

    def plan_cost(self, tau: Tensor, point_cloud: PointCloud) -> Tensor:
        """(B,) overlap (m) summed over samples along the whole plan: the candidates' ranking cost."""
        return sum(overlap.sum(dim=(1, 2)) for overlap in self.penetration(tau, point_cloud, tau.shape[1] - 1))

    def path_length(self, tau: Tensor) -> Tensor:
        """(B,) length (m) of the plan's polyline of positions."""
        positions = self.poses_in_world(tau)[..., :3]
        return torch.linalg.vector_norm(positions[:, 1:] - positions[:, :-1], dim=-1).sum(dim=-1)

    def select(self, candidates: Tensor, point_cloud: PointCloud) -> Tensor:
        """(B, K, N, d) candidates per environment -> (B, K) their rank: lowest cost, path length breaking ties.

        `point_cloud` is each environment's own (B rows); it is repeated over the K candidates here.
        """
        batch, k = candidates.shape[:2]
        flat = candidates.flatten(0, 1)
        cost = self.plan_cost(flat, repeat_cloud(point_cloud, k)).view(batch, k)
        length = self.path_length(flat).view(batch, k)
        # Costs within a micrometre are a tie (sums of float32 overlaps): the shorter plan wins.
        tied = cost <= cost.amin(dim=1, keepdim=True) + 1e-6
        return torch.where(tied, length, torch.inf).argmin(dim=1)


def best_of_candidates(candidates: Tensor, check: PriorQualityCheck, point_cloud: PointCloud) -> Tensor:
    """(B, K, N, d) -> (B, N, d): each environment's lowest-cost candidate, path length breaking ties."""
    chosen = check.select(candidates, point_cloud)
    return candidates[torch.arange(len(candidates), device=candidates.device), chosen]


def batched_candidates(
    denoiser: GuidedDenoiser,
    context: TaskContext,
    point_cloud: PointCloud,
    k: int,
    level: int,
    horizon: int,
    tau_prior: Tensor | None = None,
    m: int = 0,
    prior_resampling: str = "pad",
    clamp_goal: bool = True,
    prefix: CommittedPrefix | None = None,
) -> Tensor:
    """(B, k, N, d) candidates from ONE batched pass of Algorithm 1 over B * k trajectories.

    `level` = T draws fresh plans from Gaussian noise (Algorithm 2, lines 4-6); a lower level re-noises
    `tau_prior`'s unexecuted rest (after its first m executed waypoints) to that level as the CAPE
    refinement does (lines 9-12), each candidate with its own noise. With a committed `prefix` (real-time
    chunking) its waypoints are clamped in every candidate and a lower level re-noises `prefix.prior`
    (`refine_with_committed_prefix`); `tau_prior` and `m` are then unused.
    """
    batch = context.start.shape[0]
    context_k, cloud_k = repeat_candidates(context, point_cloud, k)
    if prefix is not None:
        prefix_k = prefix.repeated(k)
        if level == denoiser.schedule.num_diffusion_steps or prefix.prior is None:
            plans = initial_planning(denoiser, context_k, cloud_k, horizon, clamp_goal, prefix_k.waypoints)
        else:
            plans = refine_with_committed_prefix(denoiser, prefix_k, level, context_k, cloud_k)
    elif level == denoiser.schedule.num_diffusion_steps or tau_prior is None:
        plans = initial_planning(denoiser, context_k, cloud_k, horizon, clamp_goal=clamp_goal)
    else:
        prior_k = tau_prior.repeat_interleave(k, dim=0)
        plans = prior_seeded_refinement(denoiser, prior_k, m, level, context_k, cloud_k, prior_resampling)
    return plans.view(batch, k, *plans.shape[1:])


@dataclass
class EscalationLadder:
    """What to do when the prior-quality check fires: rungs of batched candidates, cheapest first.

    Each rung is one network call over `candidates` trajectories per environment, from noise level
    `levels[i]` (a re-noised prior below T, fresh plans from noise at T). After a rung, each environment
    that fired keeps the best of its current plan and the rung's candidates (lowest `plan_cost`, path
    length breaking ties); the ladder stops as soon as no environment's kept plan fires any more.
    Environments whose plan passed are left as they are (their rows are computed and discarded: one
    batched call is cheaper on a CPU than gathering them out).
    """

    check: PriorQualityCheck
    levels: tuple[int, ...]
    candidates: int

    def climb(
        self,
        tau: Tensor,
        denoiser: GuidedDenoiser,
        context: TaskContext,
        point_cloud: PointCloud,
        tau_prior: Tensor | None,
        m: int,
        prior_resampling: str,
        clamp_goal: bool,
        prefix: CommittedPrefix | None = None,
    ) -> tuple[Tensor, int]:
        """The plan to follow (B, N, d) and how many rungs were climbed (0: the check did not fire).

        `tau_prior` None (a plan from noise, not a CAPE refinement) skips the rungs below T. With a
        committed `prefix` the check starts after it, every candidate keeps it, and the rungs below T
        re-noise `prefix.prior` (skipped where it is None).
        """
        committed = 0 if prefix is None else prefix.length
        refines = tau_prior is not None if prefix is None else prefix.prior is not None
        fired = self.check.fires(tau, point_cloud, committed)
        rungs = 0
        T = denoiser.schedule.num_diffusion_steps
        for level in self.levels:
            if not fired.any():
                break
            if not refines and level < T:
                continue
            rungs += 1
            candidates = batched_candidates(
                denoiser, context, point_cloud, self.candidates, level, tau.shape[1], tau_prior, m,
                prior_resampling, clamp_goal, prefix,
            )
            best = best_of_candidates(torch.cat([tau.unsqueeze(1), candidates], dim=1), self.check, point_cloud)
            tau = torch.where(fired.view(-1, 1, 1), best, tau)
            fired = self.check.fires(tau, point_cloud, committed)
        return tau, rungs


@dataclass
class RecedingHorizonPlanner:
    """The plan a rollout follows and when it is replaced, for one of the four methods.

    Attributes:
        method: "cape", "mpd", "mpd_refine" or "dp_guidance" (see `CapeConfig`).
        tau_0: the current plan (B, N, d) in the normalised space, None before the first plan.
        plan_candidates: K, plans from noise drawn per environment in one batched call, the best kept
            (1: the paper's single plan).
        check: the prior-quality check (None: the paper's planners, which never check).
        ladder: what runs when the check fires (None with `check` None).
        first_plan_wall_times / refinement_wall_times: seconds per planning call (one batched pass of
            Algorithm 1 over all environments, check and escalation included), first plans and re-plans
            apart.
        first_plan_rungs / refinement_rungs: escalation rungs climbed at each of those calls (0: the
            check did not fire), recorded only when `check` is set.
        moving_m / moving_delta: m and delta while the cloud shows moving points (`PointCloud.motion`; None:
            `m`, `delta`); `schedule` picks them at every call. moving_m is every re-planning planner's
            period, moving_delta CAPE's noise level.
        moving_escalation: whether the ladder runs while the cloud shows moving points (False: the plan is
            kept as denoised, and the call records 0 rungs).
        rtc_escalation: whether the ladder runs under real-time chunking (`next_chunk`; False: each plan kept
            as denoised, 0 rungs), where one slow call sets every later call's delay and the first holds the arm.
        rtc_plan_candidates: K of the plans from noise in `next_chunk` (None: `plan_candidates`).
    """

    method: str
    denoiser: GuidedDenoiser
    horizon: int
    m: int
    delta: int
    prior_resampling: str = "pad"
    plan_candidates: int = 1
    check: PriorQualityCheck | None = None
    ladder: EscalationLadder | None = None
    tau_0: Tensor | None = None
    next_waypoint: int = 1
    first_plan_wall_times: list[float] = field(default_factory=list)
    refinement_wall_times: list[float] = field(default_factory=list)
    first_plan_rungs: list[int] = field(default_factory=list)
    refinement_rungs: list[int] = field(default_factory=list)
    moving_m: int | None = None
    moving_delta: int | None = None
    moving_escalation: bool = True
    rtc_escalation: bool = True
    rtc_plan_candidates: int | None = None
    # The m of the last observation's schedule: how many waypoints of the current plan run before the next call.
    current_m: int | None = None

    def schedule(self, point_cloud: PointCloud) -> tuple[int, int]:
        """(m, delta) for this observation: the moving ones where its cloud has moving points."""
        if point_cloud.motion is None:
            m, delta = self.m, self.delta
        else:
            m = self.m if self.moving_m is None else self.moving_m
            delta = self.delta if self.moving_delta is None else self.moving_delta
        self.current_m = m
        return m, delta

    @property
    def needs_first_plan(self) -> bool:
        return self.tau_0 is None

    def next_target(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        """The next waypoint to execute (B, d), planning or refining first when the prefix is used up."""
        if self.tau_0 is None:
            self.tau_0 = self._timed(self.first_plan_wall_times, self._first_plan, context, point_cloud)
            self.next_waypoint = 1
        elif self.next_waypoint > self.schedule(point_cloud)[0] and self.method != "mpd":
            self.tau_0 = self._timed(self.refinement_wall_times, self._replan, context, point_cloud)
            self.next_waypoint = 1
        target = self.tau_0[:, min(self.next_waypoint, self.horizon - 1)]
        self.next_waypoint += 1
        return target

    def next_chunk(
        self, context: TaskContext, point_cloud: PointCloud, delay: int, left_over: Tensor | None
    ) -> Tensor:
        """The next plan (B, N, d) under real-time chunking; it becomes the current plan.

        Waypoints 1..`delay` are the committed prefix (`committed_prefix`): what the robot executes while
        this plan is computed. "cape" refines its prior from the prefix's end (`refine_with_committed_prefix`)
        when there is a previous plan, the other planners (and CAPE's first plan) plan from noise with
        the prefix clamped; best-of-K, the check and the escalation ladder apply as in `next_target`.
        """
        m, delta = self.schedule(point_cloud)
        prefix = self.committed_prefix(context, delay, left_over, m)
        first = self.tau_0 is None
        begin = time.perf_counter()
        if self.method == "cape" and prefix.prior is not None:
            tau = refine_with_committed_prefix(self.denoiser, prefix, delta, context, point_cloud)
        else:
            prefix = CommittedPrefix(prefix.waypoints)  # a plan from noise has no prior to re-noise
            tau = self._from_noise(context, point_cloud, prefix, candidates=self.rtc_plan_candidates)
        rungs = self.first_plan_rungs if first else self.refinement_rungs
        tau = self._escalated(tau, rungs, context, point_cloud, tau_prior=None, executed=m, prefix=prefix,
                              escalate=self.rtc_escalation)
        (self.first_plan_wall_times if first else self.refinement_wall_times).append(time.perf_counter() - begin)
        self.tau_0, self.next_waypoint = tau, 1
        return tau

    def committed_prefix(self, context: TaskContext, delay: int, left_over: Tensor | None,
                         m: int | None = None) -> CommittedPrefix:
        """The committed prefix of `delay` waypoints and the prior behind it, per environment.

        `left_over` (B, T, d) (or None: nothing queued, the arm holds still) is what is queued for the
        arm, waypoint 1 of the next plan first; trailing all-zero rows are LeRobot's padding. A left-over
        that is a slice of the current plan continues along it (the robot's queue holds the whole
        chunk, the left-over may be cut short); where the queue runs out the arm holds its last target.
        The previous plan is the current plan (without a left-over: after m executed waypoints, as
        Algorithm 2 re-plans; `m` None: the planner's), else a left-over of another origin; with neither
        the prior is None.
        """
        m = self.m if m is None else m
        waypoints, priors = [], []
        for b in range(len(context.start)):
            start, goal = context.start[b], context.goal[b]
            plan = None if self.tau_0 is None else self.tau_0[b]
            if left_over is None:
                queued = start.new_zeros(0, start.shape[-1])
                rest = None if plan is None else plan[m + 1 : -1]
            else:
                queued = without_padding(left_over[b])
                offset = None if plan is None else offset_in(plan[1:], queued)
                if offset is not None:
                    queued = plan[1 + offset :]
                    rest = queued[delay:-1]  # the plan's last waypoint is the goal, added again below
                else:
                    rest = None if plan is None and not len(queued) else queued[delay:]
            hold = (queued[-1] if len(queued) else start).expand(max(delay - len(queued), 0), -1)
            committed = torch.cat([queued[:delay], hold])
            waypoints.append(committed)
            if rest is not None:
                priors.append(committed_prior(start, committed, rest, goal, self.horizon, self.prior_resampling))
        prior = torch.stack(priors) if len(priors) == len(waypoints) else None
        return CommittedPrefix(torch.stack(waypoints), prior)

    def _from_noise(
        self, context: TaskContext, point_cloud: PointCloud, prefix: CommittedPrefix | None = None,
        candidates: int | None = None,
    ) -> Tensor:
        """A plan from Gaussian noise, best of `candidates` (None: `plan_candidates`) by the check's cost."""
        clamp_goal = self.method != "dp_guidance"
        committed = None if prefix is None else prefix.waypoints
        candidates = self.plan_candidates if candidates is None else candidates
        if candidates == 1:
            return initial_planning(self.denoiser, context, point_cloud, self.horizon, clamp_goal=clamp_goal,
                                    committed=committed)
        plans = batched_candidates(
            self.denoiser, context, point_cloud, candidates, self.denoiser.schedule.num_diffusion_steps,
            self.horizon, clamp_goal=clamp_goal, prefix=prefix,
        )
        return best_of_candidates(plans, self.check, point_cloud)

    def _escalated(
        self,
        tau: Tensor,
        rungs: list[int],
        context: TaskContext,
        point_cloud: PointCloud,
        tau_prior: Tensor | None,
        executed: int | None = None,
        prefix: CommittedPrefix | None = None,
        escalate: bool = True,
    ) -> Tensor:
        """The ladder climbed where the check fires; `executed`: waypoints of `tau_prior` executed (None: m).
        `escalate` False, or moving points without `moving_escalation`: kept as denoised (0 rungs)."""
        if self.ladder is None:
            return tau
        if not escalate or (point_cloud.motion is not None and not self.moving_escalation):
            rungs.append(0)
            return tau
        tau, climbed = self.ladder.climb(
            tau, self.denoiser, context, point_cloud, tau_prior, self.m if executed is None else executed,
            self.prior_resampling,
            clamp_goal=self.method != "dp_guidance", prefix=prefix,
        )
        rungs.append(climbed)
        return tau

    def _first_plan(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        tau = self._from_noise(context, point_cloud)
        return self._escalated(tau, self.first_plan_rungs, context, point_cloud, tau_prior=None)

    def _replan(self, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        if self.method == "cape":
            # The waypoints executed since the plan: m, or more where the schedule changed in between.
            executed, delta = self.next_waypoint - 1, self.schedule(point_cloud)[1]
            tau = prior_seeded_refinement(
                self.denoiser, self.tau_0, executed, delta, context, point_cloud, self.prior_resampling
            )
            return self._escalated(tau, self.refinement_rungs, context, point_cloud, tau_prior=self.tau_0,
                                   executed=executed)
        tau = self._from_noise(context, point_cloud)
        return self._escalated(tau, self.refinement_rungs, context, point_cloud, tau_prior=None)

    @staticmethod
    def _timed(record: list[float], plan, context: TaskContext, point_cloud: PointCloud) -> Tensor:
        begin = time.perf_counter()
        tau_0 = plan(context, point_cloud)
        record.append(time.perf_counter() - begin)
        return tau_0
