"""Configuration of `cape_dp_guidance`: LeRobot's `DiffusionConfig` plus the collision guidance of `cape`."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.utils.constants import OBS_ENV_STATE

from lerobot_cape.constants import OBS_GOAL
from lerobot_cape.policy.configuration_cape import GUIDANCE_SPACES
from lerobot_cape.policy.motion import validate_motion_settings

# Diffusion Policy takes no goal input of its own; a state-only policy must have an environment state
# (`DiffusionConfig.validate_features`), so the 9-D goal pose travels as that.
GOAL_RENAME_MAP = {OBS_GOAL: OBS_ENV_STATE}


@PreTrainedConfig.register_subclass("cape_dp_guidance")
@dataclass
class CapeDPGuidanceConfig(DiffusionConfig):
    """A trained `diffusion` checkpoint's configuration plus the guidance CAPE applies (DP+Guidance).

    Every `DiffusionConfig` field keeps its meaning and its value from the checkpoint (`horizon`,
    `n_obs_steps`, `n_action_steps`, `down_dims`, the DDPM scheduler, ...); `from_diffusion_config`
    builds this from one. The fields below are `CapeConfig`'s, with the same names and conventions, so one
    `inference` setting of the main job applies to both policies. Users usually change `guidance_scale`.

    Args:
        guidance_scale: lambda, strength of the collision-cost gradient step; 0 samples exactly as
            LeRobot's `DiffusionPolicy` does (the DP row of Table I).
        guidance_space: where the step -lambda * grad L is taken, as in `CapeConfig`: "normalized" on the
            min-max-normalised action chunk (LeRobot normalises actions with MIN_MAX and the action
            statistics, as `cape` does, so the two spaces are the same), "metric" on the positions in metres.
        chi: guidance start step, counted on CAPE's schedule of `chi_reference_steps` steps: guidance is
            applied at the diffusion timesteps t (0-based, diffusers' `noise_scheduler.timesteps`) with
            t + 1 <= chi * num_train_timesteps / chi_reference_steps, the same last part of the noise
            schedule (CAPE's defaults 5 of 25: the last 20 of Diffusion Policy's 100 DDPM steps).
        chi_reference_steps: T of the CAPE schedule that `chi` counts on (`CapeConfig.num_diffusion_steps`).
        sphere_radius: r_eef, radius (m) of the sphere approximating the end-effector in the cost.
        safety_margin: epsilon, safety distance (m) added to the radius in the cost.
        obstacle_motion, motion_horizon_s, control_period_s: time-indexed guidance, as `CapeConfig`'s
            (action j of a chunk is j - (n_obs_steps - 1) control periods after the observation).
        moving_margin: metres nearer the moving points count in the time-indexed cost, as `CapeConfig`'s
            (0: as near as they are; only with `obstacle_motion`).
    """

    guidance_scale: float = 0.2
    guidance_space: str = "normalized"
    chi: int = 5
    chi_reference_steps: int = 25
    sphere_radius: float = 0.08
    safety_margin: float = 0.06
    obstacle_motion: str = "none"
    motion_horizon_s: float = 1.0
    control_period_s: float = 0.1
    moving_margin: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        validate_motion_settings(self.obstacle_motion, self.motion_horizon_s, self.control_period_s,
                                 self.moving_margin)
        if self.guidance_space not in GUIDANCE_SPACES:
            raise ValueError(
                f"guidance_space: expected one of {GUIDANCE_SPACES}, got {self.guidance_space!r}"
            )
        if self.guidance_scale < 0:
            raise ValueError(f"guidance_scale: expected lambda >= 0, got {self.guidance_scale}")
        if not 0 <= self.chi <= self.chi_reference_steps:
            raise ValueError(
                f"chi: expected 0 <= chi <= chi_reference_steps={self.chi_reference_steps}, got {self.chi}"
            )
        if NormalizationMode(self.normalization_mapping.get("ACTION")) is not NormalizationMode.MIN_MAX:
            raise ValueError(
                f"normalization_mapping['ACTION']: expected MIN_MAX (the collision cost unnormalises with "
                f"min/max), got {self.normalization_mapping.get('ACTION')!r}"
            )

    @property
    def guided_timesteps(self) -> int:
        """How many of the lowest diffusion timesteps (t = 0, 1, ...) take a guidance step."""
        return round(self.chi * self.num_train_timesteps / self.chi_reference_steps)

    @classmethod
    def from_diffusion_config(cls, config: DiffusionConfig, **guidance) -> CapeDPGuidanceConfig:
        """This config with every field of a `diffusion` checkpoint's config, and the given guidance fields."""
        if type(config) is not DiffusionConfig:
            raise ValueError(
                f"config: expected a DiffusionConfig (policy type 'diffusion'), got {type(config).__name__}"
            )
        values = {f.name: getattr(config, f.name) for f in fields(DiffusionConfig) if f.init}
        return cls(**values, **guidance)

    @classmethod
    def from_diffusion_checkpoint(
        cls, pretrained_name_or_path: str | Path, **guidance
    ) -> CapeDPGuidanceConfig:
        """Reads a `diffusion` checkpoint's config.json (local folder or Hub repo id)."""
        config = PreTrainedConfig.from_pretrained(pretrained_name_or_path)
        if type(config) is not DiffusionConfig:
            raise ValueError(
                f"{pretrained_name_or_path}: expected a checkpoint of policy type 'diffusion', got type "
                f"{config.type!r}"
            )
        guided = cls.from_diffusion_config(config, **guidance)
        guided.pretrained_path = config.pretrained_path
        return guided
