"""Helpers of the policy tests: a tiny real LeRobotDataset of point-to-point demonstrations, tiny configs,
world-unit tasks, and a rollout through the real processors."""

from __future__ import annotations

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_cape.constants import (
    ACTION,
    OBS_GOAL,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_STATE,
    POSE_DIM,
    TASK_DESCRIPTION,
)
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors
from lerobot_cape.rotations import matrix_to_rot6d

POSE_NAMES = ["x", "y", "z", "r1", "r2", "r3", "r4", "r5", "r6"]
FEATURES = {
    key: {"dtype": "float32", "shape": (POSE_DIM,), "names": POSE_NAMES} for key in (OBS_STATE, OBS_GOAL, ACTION)
}
WAYPOINT_SPACING = 0.025


def _rotation_about_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    # Gripper pointing down (z axis of the hand along -z of the world), then a yaw.
    down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ down


def synthetic_demonstration(rng: np.random.Generator, max_frames: int) -> np.ndarray:
    """A straight-ish point-to-point TCP path (slight arc, yaw turning), 0.025 m between frames."""
    start = np.array([rng.uniform(0.3, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.25)])
    frames = int(rng.integers(max_frames // 2, max_frames + 1))
    direction = rng.normal(size=3) * np.array([0.2, 1.0, 0.1]) + np.array([1.0, 0.0, 0.0])
    direction /= np.linalg.norm(direction)
    goal = start + direction * WAYPOINT_SPACING * (frames - 1)
    s = np.linspace(0.0, 1.0, frames)[:, None]
    arc = np.sin(np.pi * s) * np.array([0.0, 0.0, rng.uniform(0.0, 0.05)])
    positions = start + s * (goal - start) + arc
    yaws = np.linspace(0.0, rng.uniform(-0.5, 0.5), frames)
    rotations = np.stack([matrix_to_rot6d(_rotation_about_z(yaw)) for yaw in yaws])
    return np.concatenate([positions, rotations], axis=1).astype(np.float32)


def write_dataset(root, episodes: int, max_frames: int, seed: int = 0) -> LeRobotDataset:
    rng = np.random.default_rng(seed)
    dataset = LeRobotDataset.create(
        repo_id="local/cape_tiny", fps=10, features=FEATURES, root=root, use_videos=False
    )
    for _ in range(episodes):
        poses = synthetic_demonstration(rng, max_frames)
        goal = poses[-1]
        # Frame i: state = pose i, action = pose i+1 (the next waypoint); the last action is the goal.
        for state, action in zip(poses[:-1], poses[1:], strict=True):
            dataset.add_frame({OBS_STATE: state, OBS_GOAL: goal, ACTION: action, "task": TASK_DESCRIPTION})
        dataset.save_episode()
    dataset.finalize()
    return dataset


TINY_NETWORK = {
    "horizon": 16, "history_length": 4, "max_demonstration_length": 24, "unet_base_dim": 8, "unet_dim_mults": (1, 2),
    "context_dim": 16, "attention_heads": 2, "time_embed_dim": 16, "num_diffusion_steps": 10, "chi": 5, "delta": 2, "m": 2,
}


def tiny_config(**overrides) -> CapeConfig:
    config = CapeConfig(device="cpu", push_to_hub=False, **{**TINY_NETWORK, **overrides})
    config.input_features = {
        OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
        OBS_GOAL: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
    }
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    return config




def task_in_workspace(stats, batch: int = 1, points: int = 256, obstacle: bool = True) -> dict:
    """World-unit observation: start and goal inside the dataset's box, an obstacle cloud between them."""
    low, high = torch.as_tensor(stats[ACTION]["min"]).float(), torch.as_tensor(stats[ACTION]["max"]).float()
    mean = torch.as_tensor(stats[ACTION]["mean"]).float()
    start, goal = mean.clone(), mean.clone()
    start[:3] = low[:3] + 0.2 * (high[:3] - low[:3])
    goal[:3] = low[:3] + 0.8 * (high[:3] - low[:3])
    generator = torch.Generator().manual_seed(3)
    centre = (start[:3] + goal[:3]) / 2
    cloud = centre + (torch.rand(batch, points, 3, generator=generator) - 0.5) * 0.1
    return {
        OBS_STATE: start.expand(batch, -1).clone(),
        OBS_GOAL: goal.expand(batch, -1).clone(),
        OBS_POINT_CLOUD: cloud,
        OBS_POINT_CLOUD_MASK: torch.full((batch, points), 1.0 if obstacle else 0.0),
    }


class NetworkPassCounter:
    """Counts forward passes of the real epsilon network with a forward hook."""

    def __init__(self, policy):
        self.calls = 0
        policy.model.unet.register_forward_hook(self._count)

    def _count(self, module, inputs, output):
        self.calls += 1

    def take(self) -> int:
        calls, self.calls = self.calls, 0
        return calls


def rollout(policy, observation: dict, steps: int) -> list[torch.Tensor]:
    preprocessor, postprocessor = make_cape_pre_post_processors(policy.config, dataset_stats=stats_of(policy))
    actions = []
    with torch.inference_mode():
        for _ in range(steps):
            batch = preprocessor(dict(observation))
            actions.append(postprocessor(policy.select_action(batch)))
    return actions


def stats_of(policy):
    return {ACTION: {"min": policy.model.action_min, "max": policy.model.action_max}}
