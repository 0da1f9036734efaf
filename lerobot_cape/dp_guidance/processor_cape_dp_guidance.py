"""Pre/post-processing of `cape_dp_guidance`: LeRobot's default pipeline, the goal renamed, the cloud kept."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs.types import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import GOAL_RENAME_MAP, CapeDPGuidanceConfig
from lerobot_cape.policy.processor_cape import AddCapeBatchDimensionStep


# Not LeRobot's rename step: `lerobot-eval` overrides that step's map with its own `--rename_map` (empty
# by default). Not in the step registry either, so the saved pipeline records this class's import path.
@dataclass
class GoalAsEnvironmentStateStep(ObservationProcessorStep):
    """Hands the environment's `observation.goal` to Diffusion Policy as `observation.environment_state`."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        return {GOAL_RENAME_MAP.get(key, key): value for key, value in observation.items()}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return {
            kind: {GOAL_RENAME_MAP.get(k, k): v for k, v in group.items()} for kind, group in features.items()
        }


def make_cape_dp_guidance_pre_post_processors(
    config: CapeDPGuidanceConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename (goal -> environment state) -> batch (state, goal; cloud, mask) -> device -> normalise; unnormalise -> cpu.

    The steps of `make_diffusion_pre_post_processors`, with two differences: the environment's
    `observation.goal` becomes the `observation.environment_state` the network was trained on, and the
    point cloud and its mask get a batch dimension; neither is a policy feature, so they pass the
    normaliser in metres.
    """
    steps = make_default_policy_processor_steps(config, dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            GoalAsEnvironmentStateStep(),
            steps.add_batch_dim,
            AddCapeBatchDimensionStep(),
            steps.to_device,
            steps.normalize,
        ],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
