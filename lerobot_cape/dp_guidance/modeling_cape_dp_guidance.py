"""`cape_dp_guidance`: LeRobot's `DiffusionPolicy` with CAPE's collision guidance inside its denoising loop.

A subclass, not a fork: the network, the observation queues, the chunking and LeRobot's own
`DiffusionModel.conditional_sample` loop are used as they are. For a guided sample the model hands that loop
a scheduler whose `step` is diffusers' `step` followed by the guidance step of Algorithm 1
(`-guidance_scale * grad L`, `lerobot_cape.policy.diffusion.guidance_gradient`, the `SphereCollisionCost`
of `cape`) at the last timesteps of the schedule (`CapeDPGuidanceConfig.chi`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import torch
from huggingface_hub.constants import CONFIG_NAME
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy
from lerobot.processor import PolicyProcessorPipeline, UnnormalizerProcessorStep
from torch import Tensor

from lerobot_cape.constants import ACTION, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK
from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
from lerobot_cape.policy import work
from lerobot_cape.policy.collision_cost import SphereCollisionCost
from lerobot_cape.policy.diffusion import PointCloud, guidance_gradient
from lerobot_cape.policy.motion import ObstacleMotion, PointIdentityMotion, moving_points, observed_velocities

# LeRobot's min-max normaliser replaces a zero range by this epsilon; the inverse here must match it.
_MIN_MAX_EPS = 1e-8
POSTPROCESSOR_FILE = "policy_postprocessor.json"


class CapeDPGuidancePolicy(DiffusionPolicy):
    """DP+Guidance: a `diffusion` checkpoint sampled with collision guidance (`guidance_scale=0`: plain DP).

    `from_pretrained` loads a checkpoint of type `diffusion` (what `lerobot-train --policy.type=diffusion`
    writes) or of type `cape_dp_guidance` (`lerobot_cape.dp_guidance.checkpoint`, for `lerobot-eval`), and the
    action statistics from its saved postprocessor (the cost is in metres).

    Rollout use, as `CapePolicy`: `select_action(batch)` with `observation.point_cloud` (B, P, 3, metres) and
    `observation.point_cloud_mask` (B, P) in the batch (missing or all-zero: no guidance);
    `planned_trajectory()` -> the last sampled chunk (B, horizon, 9) in world units;
    `first_plan_wall_times` / `refinement_wall_times`: seconds per chunk (the first after `reset()` / the
    others), accumulated across resets.
    """

    config_class = CapeDPGuidanceConfig
    name = "cape_dp_guidance"

    def __init__(
        self,
        config: CapeDPGuidanceConfig,
        dataset_stats: dict[str, dict[str, Tensor]] | None = None,
        **kwargs,
    ):
        if not isinstance(config, CapeDPGuidanceConfig):
            raise ValueError(
                f"config: expected a CapeDPGuidanceConfig (policy type 'cape_dp_guidance'), got "
                f"{type(config).__name__}; build one with CapeDPGuidanceConfig.from_diffusion_config"
            )
        super().__init__(config, **kwargs)
        self.first_plan_wall_times: list[float] = []
        self.refinement_wall_times: list[float] = []
        self.diffusion = GuidedDiffusionModel(config)  # the same parameters and names as DiffusionModel's
        if dataset_stats is not None and ACTION in dataset_stats:
            self.diffusion.set_action_stats(dataset_stats[ACTION]["min"], dataset_stats[ACTION]["max"])

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path, *, config: CapeDPGuidanceConfig | None = None, **kwargs
    ):
        """LeRobot's loader; a `diffusion` checkpoint gets this policy's default guidance fields."""
        if config is None:
            config = _config_of_checkpoint(pretrained_name_or_path)
        policy = super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)
        policy.diffusion.set_action_stats(*action_stats_of_checkpoint(pretrained_name_or_path))
        return policy

    def reset(self) -> None:
        super().reset()
        self._chunks_since_reset = 0
        self._motion = PointIdentityMotion() if self.config.obstacle_motion.startswith("point_identity") else None
        self._obstacle_motion: ObstacleMotion | None = None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """LeRobot's `select_action`, the batch's cloud first read for its moving points (`obstacle_motion`)."""
        self.observe_obstacles(batch)
        return super().select_action(batch, noise=noise)

    def observe_obstacles(self, batch: dict[str, Tensor]) -> None:
        """One control period's cloud, for the velocities of its points (with `obstacle_motion`; the real-time
        executor calls it every period, as `select_action` does)."""
        cloud = _point_cloud(batch) if self.config.obstacle_motion != "none" else None
        if cloud is None:
            return
        if self.config.obstacle_motion == "observed":
            self._obstacle_motion = moving_points(self.config, cloud.mask, observed_velocities(batch, cloud.mask))
            return
        elapsed = torch.full((len(cloud.points),), self.config.control_period_s)
        self._obstacle_motion = moving_points(self.config, cloud.mask,
                                              self._motion.update(cloud.points, cloud.mask, elapsed))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """LeRobot's chunk, sampled with guidance against the batch's point cloud; timed."""
        self.diffusion.point_cloud = _point_cloud(batch)
        if self.diffusion.point_cloud is not None and self.config.obstacle_motion != "none":
            self.diffusion.point_cloud.motion = self._obstacle_motion
        started = time.perf_counter()
        actions = super().predict_action_chunk(batch, noise=noise)
        times = self.first_plan_wall_times if self._chunks_since_reset == 0 else self.refinement_wall_times
        times.append(time.perf_counter() - started)
        self._chunks_since_reset += 1
        return actions

    def planned_trajectory(self) -> Tensor | None:
        """The last sampled chunk (B, horizon, 9) in world units, None before the first."""
        sample = self.diffusion.last_sample
        return None if sample is None else self.diffusion.unnormalize(sample)


class GuidedDiffusionModel(DiffusionModel):
    """LeRobot's `DiffusionModel` whose `conditional_sample` takes CAPE's guidance step after each scheduler
    step at the guided timesteps. The action statistics are non-persistent buffers: the state dict stays
    exactly `DiffusionModel`'s, so a stock `diffusion` checkpoint loads strictly."""

    def __init__(self, config: CapeDPGuidanceConfig):
        super().__init__(config)
        self.register_buffer(
            "action_min", torch.full((config.action_feature.shape[0],), torch.inf), persistent=False
        )
        self.register_buffer(
            "action_max", torch.full((config.action_feature.shape[0],), torch.inf), persistent=False
        )
        self.collision_cost = SphereCollisionCost(
            config.sphere_radius,
            config.safety_margin,
            positions_in_metres=lambda tau: self.unnormalize(tau)[..., :3],
            first_step=1 - config.n_obs_steps,
        )
        self.point_cloud: PointCloud | None = None
        self.last_sample: Tensor | None = None
        # Counted work (`policy.work`), for the real-time evaluation's modelled latency; the guidance's cost
        # evaluations count themselves (`guidance_gradient`). A hook leaves the state dict as it is.
        self.unet.register_forward_hook(_count_network_pass)

    def set_action_stats(self, action_min, action_max) -> None:
        self.action_min.copy_(torch.as_tensor(action_min, dtype=torch.float32).flatten())
        self.action_max.copy_(torch.as_tensor(action_max, dtype=torch.float32).flatten())

    def _span(self) -> Tensor:
        span = self.action_max - self.action_min
        return torch.where(span == 0, torch.full_like(span, _MIN_MAX_EPS), span)

    def unnormalize(self, tau: Tensor) -> Tensor:
        """Inverse of LeRobot's MIN_MAX normalisation with the action statistics, differentiable."""
        return (tau + 1.0) / 2.0 * self._span() + self.action_min

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> Tensor:
        guided = (
            self.config.guidance_scale > 0
            and self.point_cloud is not None
            and self.config.guided_timesteps > 0
        )
        if guided and not (torch.isfinite(self.action_min).all() and torch.isfinite(self.action_max).all()):
            raise ValueError(
                "action_min/action_max: expected the action statistics (from dataset_stats or the checkpoint's "
                "postprocessor), got none: load the policy with CapeDPGuidancePolicy.from_pretrained"
            )
        scheduler = self.noise_scheduler
        if guided:
            self.noise_scheduler = _GuidedScheduler(scheduler, self.guidance_step)
        try:
            self.last_sample = super().conditional_sample(batch_size, global_cond, generator, noise)
        finally:
            self.noise_scheduler = scheduler
        return self.last_sample

    def guidance_step(self, sample: Tensor, timestep: int) -> Tensor:
        """Algorithm 1, lines 3-5, on the normalised chunk after diffusers' step (its noise included)."""
        if timestep + 1 > self.config.guided_timesteps:
            return sample
        gradient = guidance_gradient(sample, self.collision_cost, self.point_cloud)
        if self.config.guidance_space == "metric":
            # As CapeModel.metric_preconditioner: the step moves each position by -lambda * grad_p L metres.
            preconditioner = torch.ones_like(self.action_max)
            preconditioner[:3] = (2.0 / self._span()[:3]) ** 2
            gradient = gradient * preconditioner
        return sample - self.config.guidance_scale * gradient


def _count_network_pass(_module, inputs, _output) -> None:
    work.count("dp_network_calls")
    work.count("dp_network_waypoints", inputs[0].shape[0] * inputs[0].shape[1])  # (batch, horizon, action)


class _GuidedScheduler:
    """A diffusers scheduler whose `step` result is passed through `guide(prev_sample, t)`; the rest delegates."""

    def __init__(self, scheduler, guide):
        self._scheduler = scheduler
        self._guide = guide

    def __getattr__(self, name):
        return getattr(self._scheduler, name)

    def step(self, model_output: Tensor, timestep, sample: Tensor, **kwargs):
        output = self._scheduler.step(model_output, timestep, sample, **kwargs)
        return dataclasses.replace(output, prev_sample=self._guide(output.prev_sample, int(timestep)))


def _point_cloud(batch: dict[str, Tensor]) -> PointCloud | None:
    points = batch.get(OBS_POINT_CLOUD)
    if points is None:
        return None
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"{OBS_POINT_CLOUD}: expected shape (B, P, 3), got {tuple(points.shape)}")
    mask = batch.get(OBS_POINT_CLOUD_MASK)
    mask = (
        torch.ones(points.shape[:2], dtype=torch.bool, device=points.device) if mask is None else mask > 0.5
    )
    if mask.shape != points.shape[:2]:
        raise ValueError(
            f"{OBS_POINT_CLOUD_MASK}: expected shape {tuple(points.shape[:2])}, got {tuple(mask.shape)}"
        )
    return PointCloud(points=points.float(), mask=mask)


def _config_of_checkpoint(pretrained_name_or_path) -> CapeDPGuidanceConfig:
    config_file = Path(pretrained_name_or_path) / CONFIG_NAME
    saved_type = json.loads(config_file.read_text()).get("type") if os.path.isfile(config_file) else None
    if saved_type == "diffusion":
        return CapeDPGuidanceConfig.from_diffusion_checkpoint(pretrained_name_or_path)
    config = CapeDPGuidanceConfig.from_pretrained(pretrained_name_or_path)
    if not isinstance(config, CapeDPGuidanceConfig):
        raise ValueError(
            f"{pretrained_name_or_path}: expected a checkpoint of policy type 'diffusion' or 'cape_dp_guidance', "
            f"got type {config.type!r}"
        )
    return config


def action_stats_of_checkpoint(pretrained_name_or_path) -> tuple[Tensor, Tensor]:
    """(min, max) of the action, from the unnormaliser of the checkpoint's saved postprocessor."""
    postprocessor = PolicyProcessorPipeline.from_pretrained(
        pretrained_name_or_path, config_filename=POSTPROCESSOR_FILE
    )
    for step in postprocessor.steps:
        if isinstance(step, UnnormalizerProcessorStep) and ACTION in (step.stats or {}):
            return step.stats[ACTION]["min"], step.stats[ACTION]["max"]
    raise ValueError(
        f"{pretrained_name_or_path}/{POSTPROCESSOR_FILE}: expected an unnormaliser with {ACTION!r} statistics, got none"
    )
