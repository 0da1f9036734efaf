"""Pre/post-processing of the `cape` policy: LeRobot's steps, with state, goal and action in one space."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import to_tensor
from lerobot.processor.factory import make_policy_processor_pipelines

from lerobot_cape.constants import (
    ACTION,
    OBS_GOAL,
    OBS_JOINTS,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_POINT_CLOUD_VELOCITY,
    OBS_STATE,
)
from lerobot_cape.policy.configuration_cape import CapeConfig


def shared_pose_stats(dataset_stats: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]] | None:
    """The action's statistics for `observation.state`, `observation.goal` and `action` alike.

    One normalised space for all three poses keeps the start/goal clamping of the plan consistent (a
    state normalised with its own statistics would not be the same point as the equal action).
    """
    if dataset_stats is None:
        return None
    if ACTION not in dataset_stats:
        raise ValueError(f"dataset_stats: expected statistics for {ACTION!r}, got keys {sorted(dataset_stats)}")
    return {key: dict(dataset_stats[ACTION]) for key in (OBS_STATE, OBS_GOAL, ACTION)}


@dataclass
class ObservationToTensorStep(ObservationProcessorStep):
    """Turns numpy arrays (and lists) of the state, goal, point cloud and mask into float32 tensors, as a
    user's own loop passes an env's observations; LeRobot's batch step would fail on them with an
    AttributeError. Not registered, like PoseWidthCheckStep below."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        converted = dict(observation)
        for key in (OBS_STATE, OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_JOINTS, OBS_POINT_CLOUD_VELOCITY):
            value = observation.get(key)
            if value is None or isinstance(value, torch.Tensor):
                continue
            try:
                converted[key] = to_tensor(np.asarray(value))
            except (TypeError, ValueError) as error:
                raise ValueError(
                    f"{key}: expected a numeric tensor or numpy array, got {type(value).__name__} ({error})"
                ) from error
        return converted

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


# Not in LeRobot's step registry on purpose: the pipeline then records the class path, which
# PolicyProcessorPipeline.from_pretrained imports, so a saved pipeline loads without importing this first.
@dataclass
class PoseWidthCheckStep(ObservationProcessorStep):
    """Rejects a state or goal whose last dimension is not the pose width, before normalisation would fail
    with a bare broadcasting error. Training batches (B, H, 9) and rollout batches (B, 9) both pass."""

    pose_dim: int = 9

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        for key in (OBS_STATE, OBS_GOAL):
            value = observation.get(key)
            if value is not None and (value.ndim == 0 or value.shape[-1] != self.pose_dim):
                raise ValueError(
                    f"{key}: expected shape (..., {self.pose_dim}) (a 9-D pose: position + 6-D rotation), "
                    f"got {tuple(value.shape)}"
                )
        return observation

    def get_config(self) -> dict[str, Any]:
        return {"pose_dim": self.pose_dim}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@dataclass
class AddCapeBatchDimensionStep(ObservationProcessorStep):
    """Adds the batch dimension to the goal, point cloud and mask of a single observation, as LeRobot's
    AddBatchDimensionProcessorStep does for `observation.state` (it does not know these keys)."""

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        unbatched_ndim = {OBS_GOAL: 1, OBS_POINT_CLOUD: 2, OBS_POINT_CLOUD_MASK: 1, OBS_JOINTS: 1,
                          OBS_POINT_CLOUD_VELOCITY: 2}
        return {
            key: value.unsqueeze(0) if key in unbatched_ndim and value.ndim == unbatched_ndim[key] else value
            for key, value in observation.items()
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def make_cape_pre_post_processors(
    config: CapeConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> numpy to tensor -> pose width check -> batch (state; goal, cloud, mask) -> device -> normalise (poses only); unnormalise (action) -> cpu.

    Only the three 9-D poses are normalised (min-max with the action statistics); the point cloud and its
    mask pass through in metres whatever feature type the environment gives them.
    """
    pose = PolicyFeature(type=FeatureType.STATE, shape=(config.pose_dim,))
    action = PolicyFeature(type=FeatureType.ACTION, shape=(config.pose_dim,))
    stats = shared_pose_stats(dataset_stats)
    return make_policy_processor_pipelines(
        input_steps=[
            RenameObservationsProcessorStep(rename_map={}),
            ObservationToTensorStep(),
            PoseWidthCheckStep(pose_dim=config.pose_dim),
            AddBatchDimensionProcessorStep(),
            AddCapeBatchDimensionStep(),
            DeviceProcessorStep(device=config.device),
            NormalizerProcessorStep(
                features={OBS_STATE: pose, OBS_GOAL: pose, ACTION: action},
                norm_map=config.normalization_mapping,
                stats=stats,
            ),
        ],
        output_steps=[
            UnnormalizerProcessorStep(
                features={ACTION: action}, norm_map=config.normalization_mapping, stats=stats
            ),
            DeviceProcessorStep(device="cpu"),
        ],
    )
