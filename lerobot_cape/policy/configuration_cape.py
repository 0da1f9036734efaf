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
from lerobot_cape.policy.motion import validate_motion_settings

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

    Defaults are the paper's (its hyperparameter table); every field beyond the paper is off or neutral by
    default, so a default config runs the paper's CAPE. The fields you will most likely change:
    `planner` (at evaluation time: one checkpoint runs every method, `--policy.planner=mpd`),
    `guidance_scale`, `delta`, `m` and `chi` (inference), the network size (`unet_base_dim`,
    `unet_dim_mults`) for training, and, beyond the paper, `collision_geometry`, `plan_candidates`,
    `prior_check` and `arm_links`. docs/configuration.md gives every field's reason and the evidence
    behind its default.

    Notes on the inputs and outputs:
        - `observation.state` (the current 9-D TCP pose: position in metres, 6-D rotation) and
          `observation.goal` (9-D) are required inputs, `action` (the next 9-D TCP target) the output.
          All three are min-max normalised with the action's dataset statistics, so start, goal and
          plan share one space; the cost unnormalises positions to metres inside itself.
        - `observation.point_cloud` (B, P, 3, metres, world frame) and `observation.point_cloud_mask`
          (B, P) feed the guidance, never normalised; `observation.joint_positions` (B, 7, rad) is
          needed with `arm_links` only.
        - Training (plain `lerobot-train` on a dataset of demonstrations): every frame is a start point
          along its demonstration; `action_delta_indices` brings the rest of it, resampled to `horizon`
          waypoints (`lerobot_cape.policy.trajectory`).

    Args:
        horizon: N, waypoints per plan (start to goal); a multiple of 2 ** (len(unet_dim_mults) - 1).
        history_length: H, past TCP states (current included) in the task context.
        planner: "cape" (Algorithm 2: prior-seeded refinement), "mpd" (one guided plan, never
            re-planned), "mpd_refine" (a fresh guided plan every m waypoints) or "dp_guidance"
            (receding horizon, the goal only conditioning).
        delta: noise level the CAPE prior is re-noised to before each refinement (1 <= delta <= T).
        m: waypoints executed between two (re)plans.
        guidance_scale: lambda, strength of the collision-cost gradient step.
        chi: guidance at the denoising steps t <= chi.
        sphere_radius: r_eef (m), the paper's end-effector sphere.
        safety_margin: epsilon (m), added to every end-effector sphere's radius.
        collision_geometry: the end-effector in the cost: "sphere" (the paper's), "hand", "hand_wrist"
            or "hand_wrist_sphere" (`collision_cost.end_effector_spheres`).
        plan_candidates: K, plans drawn whenever a planner plans from noise; the lowest-cost one is kept.
        prior_check: check every plan's next segments and escalate where they still collide.
        arm_links: the arm's links 2-6 join the cost (full-body guidance).
        unet_base_dim: channels of the first U-Net level.
        unet_dim_mults: channel multipliers per U-Net level.
        scheduler_warmup_steps: None (the paper's constant learning rate) or warm-up steps of a cosine
            annealing to zero.
    """

    # --- The network and its trajectories (the checkpoint's; the paper's hyperparameter table) ---
    # N, the paper's trajectory length: waypoints per plan, waypoint 0 the start and N-1 the goal.
    horizon: int = 32
    # d, the paper's 9-D waypoint: position (3, m) + 6-D rotation (first two columns of R).
    pose_dim: int = POSE_DIM
    # H, the paper's observation horizon: past TCP states (current included) in the task context.
    history_length: int = 8
    # Channels of the first U-Net level: the paper gives no size; a network that trains on a CPU.
    unet_base_dim: int = 32
    # Channel multipliers per U-Net level, one downsampling between levels.
    unet_dim_mults: tuple[int, ...] = (1, 2, 4)
    # Temporal convolution kernel of the U-Net's residual blocks.
    unet_kernel_size: int = 5
    # Width of the context tokens (start, goal, H states) the U-Net cross-attends to (the paper's conditioning).
    context_dim: int = 64
    # Heads of every cross-attention layer; must divide every level's width.
    attention_heads: int = 4
    # Width of the diffusion-step embedding.
    time_embed_dim: int = 64

    # --- Diffusion (the paper's DDPM: T steps, exponential variance schedule) ---
    # T, the paper's diffusion steps: noise levels 1..T of a plan from Gaussian noise.
    num_diffusion_steps: int = 25
    # First beta of MPD's exponential schedule (the paper's "exponential").
    beta_start: float = 1e-4
    # Last beta of that schedule before clipping.
    beta_end: float = 1.0
    # Upper clip of the betas: keeps alpha_T > 0, so the posterior mean stays finite.
    max_beta: float = 0.999
    # Clip the implied clean plan to [-1, 1] before the posterior mean, as MPD does (False: the paper's formula).
    clip_denoised: bool = True

    # --- The paper's method: planner and guidance (Algorithms 1 and 2) ---
    # Which inference method runs; one checkpoint runs all four, so rows differ only in their sampling.
    planner: str = "cape"
    # delta, the paper's intermediate noise level: network passes per CAPE refinement.
    delta: int = 2
    # How the prior is made N waypoints again: "pad" keeps the plan's waypoint spacing ("interpolate" stalls).
    prior_resampling: str = "pad"
    # m, the paper's prefix length: waypoints executed between two (re)plans.
    m: int = 2
    # lambda, the paper's guidance strength.
    guidance_scale: float = 0.2
    # Where the step is taken: "normalized" as MPD's code ("metric": metres, the same in every direction).
    guidance_space: str = "normalized"
    # Poses the guidance's cost samples per segment between waypoints (1: the waypoints alone, the paper's), as
    # MPD's guide interpolates trajectories for collision: a plan whose next waypoint is far away is then
    # costed along the straight line the arm takes to it, not only where it ends.
    guidance_points_per_segment: int = 1
    # chi, the paper's guidance start step: guidance at t <= chi only, so early steps keep the data's modes.
    chi: int = 5
    # r_eef (m), the paper's end-effector sphere.
    sphere_radius: float = 0.08
    # epsilon (m), the paper's safety distance, added to every end-effector sphere.
    safety_margin: float = 0.06

    # --- Beyond the paper: the end-effector's geometry ---
    # The end-effector in the cost and the check; "sphere" is the paper's, the others cover the real hand.
    collision_geometry: str = "sphere"
    # With a hand geometry, guidance also turns the hand (the gradient w.r.t. the 6-D rotation).
    guide_rotation: bool = True

    # --- Beyond the paper: best of K, the prior-quality check and its escalation ladder ---
    # K plans from noise in one batched call, the lowest-cost kept; 1 is the paper's single plan.
    plan_candidates: int = 1
    # Check each plan's next segments and escalate where they collide (the paper leaves prior quality open).
    prior_check: bool = False
    # Segments checked: the next prefix and a little beyond (further collisions get a fresher cloud later).
    prior_check_waypoints: int = 4
    # Samples per segment: a plan's waypoints can straddle an obstacle its segment runs through.
    prior_check_points_per_segment: int = 4
    # Metres added to the spheres by the check and the ranking (not the guidance's margin, so it fires less).
    prior_check_margin: float = 0.0
    # The ladder's re-noise rungs (CAPE refinements only): more noise, more freedom to leave a bad mode.
    escalation_deltas: tuple[int, ...] = (6,)
    # The ladder's last rung: fresh plans from Gaussian noise, for every planner.
    escalation_fresh: bool = True
    # Candidates per rung, denoised as one batch.
    escalation_candidates: int = 4

    # --- Beyond the paper: the arm's links (full-body guidance) ---
    # Links 2-6 as spheres in the cost and the check, where no end-effector geometry sees the arm's collisions.
    arm_links: bool = False
    # epsilon (m) of the link spheres: their fit already exceeds the hulls, so a small margin suffices.
    arm_margin: float = 0.015

    # --- Beyond the paper: moving obstacles (time-indexed guidance, `lerobot_cape.policy.motion`) ---
    # "none" (the paper's static cost) or "point_identity": each cloud row's velocity from the previous
    # cloud's same row (tracked surface points only, not a camera's cloud); or "observed": the velocities a
    # camera pipeline estimated, `observation.point_cloud_velocity` (`lerobot_cape.perception.part_motion`).
    # Each waypoint is then checked against where the points will be when the arm gets there.
    obstacle_motion: str = "none"
    # Seconds the moving points are extrapolated at most (linearly: an obstacle that turns is not predicted).
    motion_horizon_s: float = 1.0
    # Metres of clearance the moving points get beyond the static ones' (`safety_margin`, and the arm links'
    # `arm_margin`): an arm slowed by its limits reaches a waypoint later than planned, where a moving obstacle
    # is no longer where the extrapolation put it. 0: the same clearance for every point.
    moving_margin: float = 0.0
    # Seconds between successive observations, one waypoint each: the benchmark env's 10 Hz.
    control_period_s: float = 0.1
    # m and delta while the cloud shows moving points (None: `m`, `delta` throughout): re-plan more often,
    # from more noise, only while something moves, and plan as cheaply as the static scenes allow otherwise.
    moving_m: int | None = None
    moving_delta: int | None = None
    # Whether the check's escalation ladder runs while the cloud shows moving points. False keeps the plan as
    # denoised: a climb takes several refinements' time, and under real-time chunking one slow call raises the
    # latency tracker's delay, so the committed prefix, for the rest of the episode (docs/configuration.md).
    moving_escalation: bool = True
    # Whether the ladder runs under real-time chunking (`predict_action_chunk`). False keeps each plan as
    # denoised: LeRobot's latency tracker takes the slowest call so far as every later call's delay, so one climb
    # lengthens the committed prefix of every call after it, and the first plan's climb holds the arm still for
    # longer. `select_action` (the simulation pausing while the planner thinks) is not affected.
    rtc_escalation: bool = True
    # K of a plan from noise under real-time chunking (None: `plan_candidates`). The first plan is made while the
    # arm holds still, so under a wrist camera best of 4 costs its hold time (0.26 s modelled, against 0.12 s for
    # one plan) while the obstacles move on; later plans refine (CAPE) and are unaffected (docs/configuration.md).
    rtc_plan_candidates: int | None = None

    # --- Execution: how the network runs ---
    # At inference the U-Net runs as a TorchScript trace (`unet.TracedUNet`): the same outputs bit for bit,
    # less interpreter overhead per pass (the network is small, so overhead is most of its time at batch 1).
    trace_network: bool = True

    # --- Execution: what inference accepts ---
    # A goal farther than this (m) outside the training positions' box is refused: the network never saw it.
    workspace_margin: float = 0.05

    # --- Training ---
    # Frames of the longest demonstration: the action window of a training sample.
    max_demonstration_length: int = 48
    # k start points per loaded sample (the paper's start-point augmentation); effective batch batch_size * k.
    starts_per_sample: int = 4
    # Adam, the paper's learning rate.
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    # Gradient-norm clip of lerobot-train.
    optimizer_grad_clip_norm: float = 10.0
    # None: the paper's constant learning rate; a number: warm-up steps of a cosine decay (short CPU runs).
    scheduler_warmup_steps: int | None = None
    # MIN_MAX only: the cost unnormalises positions with the action statistics' min and max.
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
        if not isinstance(self.trace_network, bool):
            raise ValueError(f"trace_network: expected true or false, got {self.trace_network!r}")
        if not isinstance(self.arm_links, bool):
            raise ValueError(f"arm_links: expected true or false, got {self.arm_links!r}")
        if not self.arm_margin >= 0:
            raise ValueError(f"arm_margin: expected a margin >= 0 m, got {self.arm_margin!r}")
        validate_motion_settings(self.obstacle_motion, self.motion_horizon_s, self.control_period_s, self.moving_margin)
        self._validate_moving_schedule()
        if self.rtc_plan_candidates is not None and (
                isinstance(self.rtc_plan_candidates, bool) or not isinstance(self.rtc_plan_candidates, int)
                or self.rtc_plan_candidates < 1):
            raise ValueError(f"rtc_plan_candidates: expected an integer >= 1, or null for plan_candidates, got "
                             f"{self.rtc_plan_candidates!r}")
        for name in ("plan_candidates", "escalation_candidates", "prior_check_waypoints", "guidance_points_per_segment",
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

    def _validate_moving_schedule(self) -> None:
        for name, value, low, high in (("moving_m", self.moving_m, 1, self.horizon - 2),
                                       ("moving_delta", self.moving_delta, 1, self.num_diffusion_steps)):
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"{name}: expected null or an integer in {low}..{high}, got {value!r}")
            if self.obstacle_motion == "none":
                raise ValueError(f"{name}: expected null with obstacle_motion 'none' (the cloud's estimated motion "
                                 f"is what switches to it), got {value!r}")
        if not isinstance(self.moving_escalation, bool):
            raise ValueError(f"moving_escalation: expected true or false, got {self.moving_escalation!r}")
        if not isinstance(self.rtc_escalation, bool):
            raise ValueError(f"rtc_escalation: expected true or false, got {self.rtc_escalation!r}")
        if not self.moving_escalation and self.obstacle_motion == "none":
            raise ValueError("moving_escalation: expected true with obstacle_motion 'none' (the cloud's estimated "
                             "motion is what switches it off), got False")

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
