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
    ENV_JOINTS,
    ENV_POINT_CLOUD,
    ENV_POINT_CLOUD_MASK,
    ENV_POINT_CLOUD_VELOCITY,
    ENV_STATE,
    OBS_GOAL,
    OBS_JOINTS,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_POINT_CLOUD_VELOCITY,
    OBS_STATE,
    POSE_DIM,
)
from lerobot_cape.envs import gym_id, parse_task
from lerobot_cape.envs.scenes import layout_split


@EnvConfig.register_subclass("panda_clutter")
@dataclass
class PandaClutterEnvConfig(EnvConfig):
    """Franka Panda clutter benchmark (paper, Table I).

    task: `<scene>_<regime>`, scene in concept / easy / medium / hard (Env1-4) / wall, or crossing / late
        (Env3 with moving obstacles), regime in full (every obstacle surface) / wrist (what the wrist depth
        camera has seen). Users change this.
    voxel_max_age: wrist regime: seconds a voxel no camera frame sees again stays in the cloud; unset: no
        limit in the static scenes, 1 s in the moving ones (`moving_obstacles.MOVING_VOXEL_MAX_AGE`).
    max_episode_steps: horizon in 0.1 s control steps (gym `max_episode_steps`).
    point_cloud_size: P, rows of the point cloud (zero padding with mask 0 below P points).
    metrics_path: if set, every finished episode appends one JSON line (outcome, collision, ...)
        there, the SR / CR / NCR that eval_info.json cannot carry (`metrics.RecordEpisodeMetrics`,
        which wraps every sub-env). Users set this for benchmarks.
    render_height / render_width: size of `render()` frames (videos).
    latency_mode / latency_periods / latency_calibration: `lerobot-eval` charges planning time as the arm's
        motion (`lerobot_cape.evaluation.realtime`, cape-reproduce's `latency` field): "fixed" (with
        latency_periods, control periods), "modelled" (with latency_calibration, a cape-calibrate-latency
        file) or "measured"; unset: LeRobot's synchronous rollout. Needs eval.batch_size=1.
    layout_split: "eval" (the benchmark's layouts) or "validation" (other layouts of the same
        scenes, for choosing settings without looking at the benchmark). Unset: $CAPE_LAYOUT_SPLIT,
        else "eval"; a value given here wins over the variable, and the resolved split is kept here.
    front_camera: wrist regime only: the fixed front camera's depth frame (front_camera_height x
        front_camera_width) is added to the cloud every step too, like the paper's real front + wrist setup.
    wrist_segmentation: wrist regime only: "robot_model" (default) keeps what a real depth camera gives and
        removes table, target and robot with `lerobot_cape.perception`; "render" draws the obstacles alone
        (perfect segmentation, the benchmark's earlier wrist regime), for comparing the two.
    point_cloud_velocity: wrist regime with a voxel_max_age (the moving scenes' by default): also hand the policy
        `observation.point_cloud_velocity`, each cloud row's velocity as the wrist camera's frames show it
        (`lerobot_cape.perception.part_motion`), for a policy with `obstacle_motion=observed`.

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
    layout_split: str | None = None
    front_camera: bool = False
    wrist_segmentation: str = "robot_model"
    front_camera_height: int = 240
    front_camera_width: int = 320
    voxel_max_age: float | None = None
    point_cloud_velocity: bool = False
    latency_mode: str | None = None
    latency_periods: float | None = None
    latency_calibration: str | None = None
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            ENV_STATE: OBS_STATE,
            ENV_GOAL: OBS_GOAL,
            ENV_POINT_CLOUD: OBS_POINT_CLOUD,
            ENV_POINT_CLOUD_MASK: OBS_POINT_CLOUD_MASK,
            ENV_JOINTS: OBS_JOINTS,
            ENV_POINT_CLOUD_VELOCITY: OBS_POINT_CLOUD_VELOCITY,
        }
    )

    def __post_init__(self):
        self.scene, self.regime = parse_task(self.task)
        self.latency_settings()  # a bad latency setting fails here, naming its field
        self.layout_split = layout_split(self.layout_split)
        if not isinstance(self.front_camera, bool):
            raise ValueError(f"front_camera: expected true or false, got {self.front_camera!r}")
        if self.front_camera and self.regime != "wrist":
            raise ValueError(f"front_camera: expected a wrist-regime task (<scene>_wrist), got {self.task!r}")
        if not isinstance(self.point_cloud_velocity, bool):
            raise ValueError(f"point_cloud_velocity: expected true or false, got {self.point_cloud_velocity!r}")
        if self.point_cloud_velocity and self.regime != "wrist":
            raise ValueError(f"point_cloud_velocity: expected a wrist-regime task (<scene>_wrist; the full regime's "
                             f"rows are tracked points), got {self.task!r}")
        if self.wrist_segmentation not in ("robot_model", "render"):
            raise ValueError(
                f"wrist_segmentation: expected 'robot_model' or 'render', got {self.wrist_segmentation!r}")
        if self.front_camera and self.wrist_segmentation != "robot_model":
            raise ValueError("front_camera: expected wrist_segmentation 'robot_model' (the front view goes through "
                             f"lerobot_cape.perception), got {self.wrist_segmentation!r}")
        for name in (
            "point_cloud_size",
            "max_episode_steps",
            "render_height",
            "render_width",
            "front_camera_height",
            "front_camera_width",
        ):
            value = getattr(self, name)
            # The env checks these too; here a bad value fails before features are built from it.
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,)),
            ENV_STATE: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
            ENV_GOAL: PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,)),
            ENV_POINT_CLOUD: PolicyFeature(type=FeatureType.ENV, shape=(self.point_cloud_size, 3)),
            ENV_POINT_CLOUD_MASK: PolicyFeature(type=FeatureType.ENV, shape=(self.point_cloud_size,)),
            ENV_JOINTS: PolicyFeature(type=FeatureType.ENV, shape=(7,)),
        }
        if self.point_cloud_velocity:
            self.features[ENV_POINT_CLOUD_VELOCITY] = PolicyFeature(type=FeatureType.ENV,
                                                                    shape=(self.point_cloud_size, 3))

    def latency_settings(self):
        """The `realtime.LatencySettings` these fields ask for, None for the synchronous rollout."""
        if self.latency_mode is None:
            for name in ("latency_periods", "latency_calibration"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: expected none without latency_mode, got {getattr(self, name)!r}")
            return None
        # Imported only when asked for: it imports the MuJoCo env, which registering this config must not.
        from lerobot_cape.evaluation.realtime import LatencySettings

        config = {"mode": self.latency_mode, "periods": self.latency_periods, "calibration": self.latency_calibration}
        return LatencySettings.from_config({k: v for k, v in config.items() if v is not None})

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
            "render_mode": self.render_mode,
            "render_height": self.render_height,
            "render_width": self.render_width,
            "layout_split": self.layout_split,
            "front_camera": self.front_camera,
            "wrist_segmentation": self.wrist_segmentation,
            "front_camera_size": (self.front_camera_height, self.front_camera_width),
            "voxel_max_age": self.voxel_max_age,
            "point_cloud_velocity": self.point_cloud_velocity,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """LeRobot's default, with these changes.

        - `gym.make(id, max_episode_steps=...)` would hand the horizon to a TimeLimit wrapper; the
          env needs it itself (its truncating step reports the outcome "not_completed"), so it
          travels in the spec's kwargs.
        - Each sub-env is wrapped in `RecordEpisodeMetrics`, which keeps every episode's record
          (the runner reads it) and writes it to `metrics_path` when that is set.
        - Outside that, LeRobot's FreezeAfterEpisodeEnd: the vector env's autoreset would otherwise
          start unseeded extra episodes after a sub-env finishes, costing simulation and adding
          records.
        - With `latency_mode` set (one env only), the vector env is marked for the latency-charged rollout
          (`realtime.install_lerobot_eval_latency`), which `lerobot-eval`'s `eval_policy` then runs.
        """
        # Imported here: the metrics wrapper imports the MuJoCo env, which registering this config must not.
        from lerobot_cape.envs.metrics import RecordEpisodeMetrics

        latency = self.latency_settings()
        if latency is not None and n_envs != 1:
            raise ValueError(f"eval.batch_size: expected 1 with env.latency_mode (the executor runs one episode at "
                             f"a time), got {n_envs}")
        if self.gym_id not in gym.registry:
            importlib.import_module(self.package_name)
        spec = copy.deepcopy(gym.spec(self.gym_id))
        spec.kwargs = {**spec.kwargs, **self.gym_kwargs}

        def _make_one():
            return RecordEpisodeMetrics(gym.make(spec, disable_env_checker=self.disable_env_checker),
                                        self.metrics_path)

        env_fns = [freeze_after_episode_end(_make_one) for _ in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(
                env_fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(env_fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        if latency is not None:
            from lerobot_cape.evaluation.realtime import install_lerobot_eval_latency

            install_lerobot_eval_latency(vec, latency)
        return {self.type: {0: vec}}
