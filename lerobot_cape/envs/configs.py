"""The LeRobot env type `panda_clutter`: `--env.type=panda_clutter --env.task=medium_wrist`."""

from __future__ import annotations

import copy
import importlib
from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end

from lerobot_cape.constants import (
    ACTION,
    ENV_GOAL,
    ENV_POINT_CLOUD,
    ENV_POINT_CLOUD_MASK,
    ENV_STATE,
    OBS_GOAL,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_STATE,
    POSE_DIM,
)
from lerobot_cape.envs import gym_id, parse_task


@EnvConfig.register_subclass("panda_clutter")
@dataclass
class PandaClutterEnvConfig(EnvConfig):
    """Franka Panda clutter benchmark (paper, Table I).

    task: `<scene>_<regime>`, scene in concept / easy / medium / hard (Env1-4), regime in full
        (every obstacle surface) / wrist (what the wrist depth camera has seen). Users change this.
    max_episode_steps: horizon in 0.1 s control steps (gym `max_episode_steps`).
    point_cloud_size: P, rows of the point cloud (zero padding with mask 0 below P points).
    metrics_path: if set, every finished episode appends one JSON line (outcome, collision, ...)
        there, the SR / CR / NCR that eval_info.json cannot carry. Users set this for benchmarks.
    render_height / render_width: size of `render()` frames (videos).

    The point cloud and its mask are FeatureType.ENV: LeRobot hands them to the policy as
    `observation.point_cloud` / `observation.point_cloud_mask`, and a policy whose normalization
    mapping leaves ENV out (cape's does) passes them through in metres.
    """

    task: str | None = "easy_full"
    fps: int = 10
    max_episode_steps: int = 200
    point_cloud_size: int = 2048
    metrics_path: str | None = None
    render_mode: str = "rgb_array"
    render_height: int = 480
    render_width: int = 640
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            ENV_STATE: OBS_STATE,
            ENV_GOAL: OBS_GOAL,
            ENV_POINT_CLOUD: OBS_POINT_CLOUD,
            ENV_POINT_CLOUD_MASK: OBS_POINT_CLOUD_MASK,
        }
    )

    def __post_init__(self):
        self.scene, self.regime = parse_task(self.task)
        if self.point_cloud_size < 1:
            raise ValueError(f"point_cloud_size: expected a positive int, got {self.point_cloud_size}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps: expected a positive int, got {self.max_episode_steps}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,)),
            ENV_STATE: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
            ENV_GOAL: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
            ENV_POINT_CLOUD: PolicyFeature(type=FeatureType.ENV, shape=(self.point_cloud_size, 3)),
            ENV_POINT_CLOUD_MASK: PolicyFeature(type=FeatureType.ENV, shape=(self.point_cloud_size,)),
        }

    @property
    def package_name(self) -> str:
        return "lerobot_cape.envs"

    @property
    def gym_id(self) -> str:
        return gym_id(self.scene, self.regime)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "max_episode_steps": self.max_episode_steps,
            "point_cloud_size": self.point_cloud_size,
            "metrics_path": self.metrics_path,
            "render_mode": self.render_mode,
            "render_height": self.render_height,
            "render_width": self.render_width,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """LeRobot's default, with two changes.

        - `gym.make(id, max_episode_steps=...)` would hand the horizon to a TimeLimit wrapper; the
          env needs it itself (to write its metrics line when it truncates), so it travels in the
          spec's kwargs.
        - Each sub-env is wrapped in LeRobot's FreezeAfterEpisodeEnd: the vector env's autoreset
          would otherwise start unseeded extra episodes after a sub-env finishes, costing
          simulation and adding lines to the metrics file.
        """
        if self.gym_id not in gym.registry:
            importlib.import_module(self.package_name)
        spec = copy.deepcopy(gym.spec(self.gym_id))
        spec.kwargs = {**spec.kwargs, **self.gym_kwargs}

        def _make_one():
            return gym.make(spec, disable_env_checker=self.disable_env_checker)

        env_fns = [freeze_after_episode_end(_make_one) for _ in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(
                env_fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}
