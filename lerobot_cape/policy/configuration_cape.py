"""Configuration of the `cape` policy (CAPE: context-aware diffusion policy via proximal mode expansion)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.optim.optimizers import AdamConfig
from lerobot.optim.schedulers import CosineAnnealingWithWarmupSchedulerConfig

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE, POSE_DIM
from lerobot_cape.policy.collision_cost import COLLISION_GEOMETRIES

PLANNERS = ("cape", "mpd", "mpd_refine", "dp_guidance")
PRIOR_RESAMPLINGS = ("interpolate", "pad")
GUIDANCE_SPACES = ("normalized", "metric")


def require_cape_checkpoint(pretrained_name_or_path: str | Path) -> None:
    """Raise a ValueError when a local checkpoint's config.json is of another policy type."""
    config_file = Path(pretrained_name_or_path) / CONFIG_NAME
    if os.path.isfile(config_file):
        try:
            saved_type = json.loads(Path(config_file).read_text()).get("type")
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(
                f"{config_file}: expected the policy config as JSON, got unreadable text ({error})"
            ) from error
        if saved_type != "cape":
            raise ValueError(
                f"{config_file}: expected a checkpoint of policy type 'cape', got type {saved_type!r}"
            )


@PreTrainedConfig.register_subclass("cape")
@dataclass
class CapeConfig(PreTrainedConfig):
    """Configuration of the CAPE policy: a trajectory diffusion model plus the inference-time planners.

    Defaults are the paper's (hyperparameter table of CAPE-paper.tex). The fields users usually change are
    `planner` (at evaluation time: one checkpoint runs all four methods), `guidance_scale`, `delta`, `m`,
    `chi`, and, for training, the network size (`unet_base_dim`, `unet_dim_mults`).

    Training data (plain `lerobot-train` on a LeRobotDataset whose episodes are demonstrations): every
    dataset frame is a random start point along its demonstration. `action_delta_indices` =
    `range(max_demonstration_length)` brings the rest of the demonstration (padding flagged in
    `action_is_pad`), `observation_delta_indices` = `range(-history_length + 1, 1)` brings the state history
    (LeRobot applies it to every `observation.*` key, so `observation.goal` arrives as (B, H, 9) and the
    last entry is used). The training trajectory is `[state_t, action_t, ..., last non-pad action]` (the
    last action of an episode is the goal), resampled to `horizon` waypoints: linear interpolation by index
    when longer, end-padding with the goal when shorter (`lerobot_cape.policy.trajectory`).

    Normalisation: `observation.state`, `observation.goal` and `action` are min-max normalised to [-1, 1]
    with the ACTION's dataset statistics, so start, goal and trajectory share one space and the boundary
    clamping is consistent. The collision cost is computed in metres: the model keeps the action statistics
    as buffers (saved in the checkpoint) and unnormalises positions differentiably inside the cost.
    `observation.point_cloud` (B, P, 3, metres, world frame) and `observation.point_cloud_mask` (B, P) are
    never normalised.

    Planners (`planner`), all using the same network and the same guidance (Algorithm 1):
      - "cape": Algorithm 2. A first plan from Gaussian noise with T guided denoising steps; its waypoints
        1..m are executed (waypoint 0 is the current state); before every next prefix the unexecuted rest,
        between the current state and the goal, is brought back to `horizon` waypoints (end-padded with
        the goal by default, see `prior_resampling`), noised to level `delta` with the forward process
        q(tau_delta | tau_0), and denoised from `delta` with the current point cloud and context (delta
        network passes per refinement).
      - "mpd": Motion Planning Diffusion (Carvalho et al.). One guided plan from noise at the start of the
        episode; the whole plan (waypoints 1..N-1) is executed, then the goal is held. Never re-plans.
      - "mpd_refine": MPD with prior-free refinement. A new guided plan from Gaussian noise (T passes) with
        the current context every m waypoints, start and goal clamped.
      - "dp_guidance": Diffusion-Policy-style receding horizon with guidance. A new guided plan from noise
        every m waypoints; the goal is only conditioning (only the start is clamped, not the goal).

    Args:
        horizon: N, waypoints per planned trajectory (waypoint 0 is the start, N-1 the goal). Must be
            divisible by 2 ** (len(unet_dim_mults) - 1).
        pose_dim: d, size of one waypoint: position (3, metres) + 6-D rotation (first two columns of R).
        history_length: H, number of past end-effector states (current included) in the task context.
        max_demonstration_length: frames of the longest demonstration; the action window per training
            sample (`action_delta_indices`). `cape-make-dataset` writes at most 48 frames an episode; a
            dataset with a longer episode is refused at policy creation (raise this field to fit it).
        starts_per_sample: k, training trajectories drawn from one loaded sample: its own frame and k - 1
            random later start points along the same window (the paper's start-point augmentation).
            The effective batch is `batch_size * k`; loading, not the network, bounds CPU training.
        num_diffusion_steps: T, diffusion steps of the DDPM (noise levels 1..T).
        beta_start: first beta of the exponential variance schedule (MPD's `exponential_beta_schedule`).
        beta_end: last beta of that schedule before clipping; betas are clipped to `max_beta` so that
            alpha_T > 0 and the posterior mean stays finite.
        max_beta: upper clip of the betas.
        clip_denoised: clip the epsilon-implied clean trajectory to the normalised data range [-1, 1] before
            forming the posterior mean (as MPD does). With False the posterior mean is exactly the paper's
            1/sqrt(alpha_t) (tau_t - (1-alpha_t)/sqrt(1-alpha_bar_t) eps).
        unet_base_dim: channels of the first U-Net level.
        unet_dim_mults: channel multipliers per U-Net level (one downsampling between levels).
        unet_kernel_size: temporal convolution kernel size.
        context_dim: width of the task-context tokens (start, goal, H history states) the U-Net
            cross-attends to.
        attention_heads: heads of every cross-attention layer (must divide every level's channels).
        time_embed_dim: width of the diffusion-step embedding.
        planner: which inference method runs: "cape", "mpd", "mpd_refine" or "dp_guidance" (see above).
            Overridable at evaluation: `lerobot-eval --policy.path=... --policy.planner=mpd`.
        delta: intermediate noise level of the CAPE prior (network passes per refinement), 1 <= delta <= T.
        prior_resampling: how the CAPE prior (current state, unexecuted rest, goal: N - m points) is made N
            waypoints again. "pad" (default): the paper's fixed-length normalisation of trajectories, which
            end-pads a sequence shorter than N with its goal (the rest always is shorter), so the waypoint
            spacing the plan learned is kept; "interpolate": LinearInterpolate read as a stretch by index,
            which shrinks the spacing by (N-1-m)/(N-1) at every refinement, so the approach to the goal
            slows down geometrically (measured: it stalls short of the goal).
        m: trajectory prefix length, waypoints executed between two (re)plans.
        guidance_scale: lambda, strength of the collision-cost gradient step.
        guidance_space: where the step -lambda * grad L is taken. "normalized": the gradient w.r.t. the
            min-max-normalised trajectory, added to it (MPD's convention); a waypoint then moves by
            lambda * (span/2)^2 * grad_p L metres, so the step depends on the dataset's box and is
            anisotropic (here the z span is a third of the y span: ten times smaller steps upwards).
            "metric": the step is taken on the positions in metres, -lambda * grad_p L, the same in every
            direction and for every dataset (lambda in metres per unit of the metric cost's gradient).
        chi: guidance start step; guidance is applied at denoising steps t <= chi.
        sphere_radius: r_eef, radius (m) of the sphere approximating the end-effector in the cost.
        safety_margin: epsilon, safety distance (m) added to the radius in the cost.
        workspace_margin: a goal whose position lies outside the training positions' bounding box (action
            statistics min/max) enlarged by this margin (m) on every side is rejected with a ValueError.
        collision_geometry: the end-effector in the collision cost (and the prior-quality check).
            "sphere" (default): the paper's single sphere of radius `sphere_radius` at the TCP. "hand":
            the spheres of `collision_cost.HAND_SPHERES`, fixed in the TCP frame over the Panda hand and
            fingers and placed by each waypoint's 6-D rotation, so that guidance can also turn the hand
            (the paper's sphere leaves the hand's corners at r + epsilon: 185 of 196 CAPE collisions
            of the full run were the hand's). "hand_wrist": those and `LINK7_SPHERES` over link 7, which is
            rigid with the hand (the wrist, where arm-only collisions start). "hand_wrist_sphere": those
            and the paper's sphere at the TCP, for a cloud that only shows what a camera has seen so far
            (wrist regime): the hand's spheres fit the seen surfaces tightly, and on validation medium_wrist
            the hand hit obstacles the wrist camera had barely seen (in 8 of 9 collisions the obstacle had
            no point in the first cloud, in 4 under 45 points at the collision step); the sphere's
            clearance below the fingers keeps the hand higher (mean TCP height over the first 10 steps
            0.227 m with the sphere, 0.174 m with the hand's spheres), clear of what is not yet seen. `safety_margin` is added to every sphere.
        arm_links: full-body guidance (beyond the paper, whose Conclusion leaves it open): the arm's links
            2-6 join the cost and the check as spheres (`collision_cost.ArmLinkSpheres`), placed along the
            plan from the arm's joint angles, which the batch must then carry as `observation.joint_positions`
            (B, 7) rad (the benchmark env provides them). On validation Env1 14 of CAPE's 16 collisions were
            the links' alone (links 3-5 in 13), which no end-effector geometry sees. False (default): the
            paper's end-effector-only cost.
        arm_margin: epsilon (m) of the link spheres in the cost (`safety_margin` is the end-effector's).
            The spheres' radii (up to 0.079 m) exceed the hulls' half thickness (0.055 m). On validation Env1 (100
            episodes, the full run's checkpoint) CAPE's SR was 0.88 at 0, 0.94 at 0.015 (default) and
            0.92 at 0.03, where 6 episodes stalled (not completed) before gaps the spheres could not pass.
        guide_rotation: with a "hand" geometry, whether guidance also turns the hand (the cost's gradient
            w.r.t. the waypoints' 6-D rotation); False moves positions only, as the paper's sphere does.
        plan_candidates: K plans from Gaussian noise drawn in one batched network call whenever a planner
            plans from noise (every first plan; every re-plan of "mpd_refine" and "dp_guidance"); the
            one with the lowest collision cost along its segments (the check's `plan_cost`), path length
            breaking ties, is kept. 1 (default): the paper's single plan.
        prior_check: after every plan, check whether its next `prior_check_waypoints` segments are still
            in collision (the end-effector geometry, grown by `prior_check_margin`, overlapping the cloud
            at `prior_check_points_per_segment` samples per segment) and, where they are, climb the
            escalation ladder: `escalation_deltas` (CAPE refinements only: the prior re-noised to that
            level), then, with `escalation_fresh`, fresh plans from noise; `escalation_candidates`
            candidates per rung in one batched network call, the best kept. False (default): the
            paper's planners, which never check.
        prior_check_waypoints: segments checked from the current state (the next prefix and a little
            beyond it; a collision further ahead is left to later refinements, with a fresher cloud).
        prior_check_points_per_segment: samples per segment between two waypoints (a plan's waypoints
            can straddle an obstacle the segment runs through).
        prior_check_margin: metres added to every sphere's radius by the check and by the candidates'
            ranking cost (not the guidance's `safety_margin`, so a plan guidance keeps within its margin
            does not fire).
        escalation_deltas: the ladder's re-noise rungs, increasing noise levels (each a CAPE refinement of
            the same prior from that level: more freedom to leave a bad mode, more network passes); a
            level at or below `delta` is skipped (it is no further from the prior than the refinement).
        escalation_fresh: the ladder's last rung: fresh plans from Gaussian noise (T passes), for every
            planner.
        escalation_candidates: candidates per rung, denoised as one batch.
        optimizer_lr: Adam learning rate.
        optimizer_betas: Adam betas.
        optimizer_eps: Adam epsilon.
        optimizer_weight_decay: Adam weight decay.
        optimizer_grad_clip_norm: gradient-norm clip used by lerobot-train.
        scheduler_warmup_steps: None (default, the paper's constant learning rate) or the number of linear
            warm-up steps of a cosine annealing to zero over the run (LeRobot's
            `cosine_annealing_with_warmup`), which the short CPU runs of the main job use.
        normalization_mapping: LeRobot's per-feature-type normalisation; CAPE supports MIN_MAX only (the
            in-cost unnormalisation assumes it).
    """

    horizon: int = 32
    pose_dim: int = POSE_DIM
    history_length: int = 8
    max_demonstration_length: int = 48
    starts_per_sample: int = 4

    num_diffusion_steps: int = 25
    beta_start: float = 1e-4
    beta_end: float = 1.0
    max_beta: float = 0.999
    clip_denoised: bool = True

    unet_base_dim: int = 32
    unet_dim_mults: tuple[int, ...] = (1, 2, 4)
    unet_kernel_size: int = 5
    context_dim: int = 64
    attention_heads: int = 4
    time_embed_dim: int = 64

    planner: str = "cape"
    delta: int = 2
    prior_resampling: str = "pad"
    m: int = 2
    guidance_scale: float = 0.2
    guidance_space: str = "normalized"
    chi: int = 5
    sphere_radius: float = 0.08
    safety_margin: float = 0.06
    workspace_margin: float = 0.05
    collision_geometry: str = "sphere"
    arm_links: bool = False
    arm_margin: float = 0.015
    guide_rotation: bool = True
    plan_candidates: int = 1
    prior_check: bool = False
    prior_check_waypoints: int = 4
    prior_check_points_per_segment: int = 4
    prior_check_margin: float = 0.0
    escalation_deltas: tuple[int, ...] = (6,)
    escalation_fresh: bool = True
    escalation_candidates: int = 4

    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        self.unet_dim_mults = tuple(self.unet_dim_mults)
        if self.planner not in PLANNERS:
            raise ValueError(f"planner: expected one of {PLANNERS}, got {self.planner!r}")
        if self.prior_resampling not in PRIOR_RESAMPLINGS:
            raise ValueError(
                f"prior_resampling: expected one of {PRIOR_RESAMPLINGS}, got {self.prior_resampling!r}"
            )
        if not 1 <= self.delta <= self.num_diffusion_steps:
            raise ValueError(
                f"delta: expected 1 <= delta <= num_diffusion_steps={self.num_diffusion_steps}, got {self.delta}"
            )
        if not 1 <= self.m <= self.horizon - 2:
            raise ValueError(f"m: expected 1 <= m <= horizon - 2 = {self.horizon - 2}, got {self.m}")
        if not 0 <= self.chi <= self.num_diffusion_steps:
            raise ValueError(f"chi: expected 0 <= chi <= {self.num_diffusion_steps}, got {self.chi}")
        if self.guidance_space not in GUIDANCE_SPACES:
            raise ValueError(f"guidance_space: expected one of {GUIDANCE_SPACES}, got {self.guidance_space!r}")
        if self.guidance_scale < 0:
            raise ValueError(f"guidance_scale: expected lambda >= 0, got {self.guidance_scale}")
        self.escalation_deltas = tuple(self.escalation_deltas)
        if self.collision_geometry not in COLLISION_GEOMETRIES:
            raise ValueError(
                f"collision_geometry: expected one of {COLLISION_GEOMETRIES}, got {self.collision_geometry!r}"
            )
        if not isinstance(self.arm_links, bool):
            raise ValueError(f"arm_links: expected true or false, got {self.arm_links!r}")
        if not self.arm_margin >= 0:
            raise ValueError(f"arm_margin: expected a margin >= 0 m, got {self.arm_margin!r}")
        for name in ("plan_candidates", "escalation_candidates", "prior_check_waypoints",
                     "prior_check_points_per_segment"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        if self.prior_check_waypoints > self.horizon - 1:
            raise ValueError(
                f"prior_check_waypoints: expected at most horizon - 1 = {self.horizon - 1} segments, got "
                f"{self.prior_check_waypoints}"
            )
        if not -self.safety_margin - self.sphere_radius < self.prior_check_margin < 1.0:
            raise ValueError(
                f"prior_check_margin: expected a margin in metres above -(sphere_radius + safety_margin) "
                f"and below 1, got {self.prior_check_margin}"
            )
        if any(not 1 <= d <= self.num_diffusion_steps for d in self.escalation_deltas) or list(
            self.escalation_deltas
        ) != sorted(set(self.escalation_deltas)):
            raise ValueError(
                f"escalation_deltas: expected increasing noise levels in 1..num_diffusion_steps="
                f"{self.num_diffusion_steps}, got {self.escalation_deltas}"
            )
        if self.starts_per_sample < 1:
            raise ValueError(f"starts_per_sample: expected >= 1, got {self.starts_per_sample}")
        if self.scheduler_warmup_steps is not None and self.scheduler_warmup_steps < 0:
            raise ValueError(f"scheduler_warmup_steps: expected None or >= 0, got {self.scheduler_warmup_steps}")
        if self.history_length < 1:
            raise ValueError(f"history_length: expected >= 1, got {self.history_length}")
        downsampling = 2 ** (len(self.unet_dim_mults) - 1)
        if self.horizon % downsampling != 0:
            raise ValueError(
                f"horizon: expected a multiple of 2 ** (len(unet_dim_mults) - 1) = {downsampling}, "
                f"got {self.horizon}"
            )
        for level_dim in (self.unet_base_dim * mult for mult in self.unet_dim_mults):
            if level_dim % self.attention_heads != 0:
                raise ValueError(
                    f"attention_heads: expected a divisor of every U-Net level width, got "
                    f"{self.attention_heads} for width {level_dim}"
                )
        for feature_type in ("STATE", "ACTION"):
            if NormalizationMode(self.normalization_mapping.get(feature_type)) is not NormalizationMode.MIN_MAX:
                raise ValueError(
                    f"normalization_mapping[{feature_type!r}]: expected MIN_MAX (the collision cost "
                    f"unnormalises with min/max), got {self.normalization_mapping.get(feature_type)!r}"
                )

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs) -> PreTrainedConfig:
        """LeRobot's loader, refusing a checkpoint whose config is another policy type."""
        require_cape_checkpoint(pretrained_name_or_path)
        config = super().from_pretrained(pretrained_name_or_path, **kwargs)
        if not isinstance(config, CapeConfig):
            raise ValueError(
                f"{pretrained_name_or_path}: expected a checkpoint of policy type 'cape', got type "
                f"{config.type!r}"
            )
        return config

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(-self.history_length + 1, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.max_demonstration_length))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineAnnealingWithWarmupSchedulerConfig | None:
        if self.scheduler_warmup_steps is None:
            return None
        return CosineAnnealingWithWarmupSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        expected = {OBS_STATE: self.input_features, OBS_GOAL: self.input_features, ACTION: self.output_features}
        for key, features in expected.items():
            feature = (features or {}).get(key)
            if feature is None:
                raise ValueError(
                    f"{key}: expected a feature of shape ({self.pose_dim},) in the dataset/env features, "
                    f"got none (features: {sorted(features or {})})"
                )
            if tuple(feature.shape) != (self.pose_dim,):
                raise ValueError(f"{key}: expected shape ({self.pose_dim},), got {tuple(feature.shape)}")
        if self.output_features[ACTION].type is not FeatureType.ACTION:
            raise ValueError(f"{ACTION}: expected feature type ACTION, got {self.output_features[ACTION].type}")
