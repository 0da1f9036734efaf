"""Runs benchmark episodes of one method on one cell and records every outcome.

Each episode is one call of LeRobot's own `lerobot.scripts.lerobot_eval.rollout` (its seeds, its
`render_callback` for videos and its `predicted_latents_callback`, called with the policy after every
`select_action`, for recorded plans), on the env `make_env` builds from the `panda_clutter` config. The
outcome, path length and path quality come from the env's own per-episode record
(`envs.metrics.RecordEpisodeMetrics`); this module adds what only the evaluation knows: the method, its
settings, the policy's plan timings and, for figures, the plans. `lerobot-eval` itself is not used
because `eval_info.json` carries neither the per-episode collision and non-completion outcomes nor the
per-refinement wall times. A job with a `latency` runs each episode through `realtime.RealTimeExecutor`
instead (every row: the cape rows by LeRobot's RTC call, DP and DP+Guidance and the OMPL rows through its
adapters), with the same hooks.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from unittest import mock

import gymnasium as gym
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.scripts import lerobot_eval
from lerobot.scripts.lerobot_eval import rollout
from lerobot.utils.io_utils import write_video
from tqdm import tqdm

from lerobot_cape.constants import ENV_POINT_CLOUD, ENV_POINT_CLOUD_MASK
from lerobot_cape.dp_guidance.configuration_cape_dp_guidance import CapeDPGuidanceConfig
from lerobot_cape.envs.metrics import EpisodeMetrics
from lerobot_cape.envs.panda_clutter_env import CONTROL_PERIOD
from lerobot_cape.evaluation.classical import CLASSICAL_PLANNERS, load_classical_policy
from lerobot_cape.evaluation.methods import (
    DIFFUSION_POLICY_PLANNERS,
    DP_CHUNK,
    Job,
    effective_settings,
    inference_defaults,
)
from lerobot_cape.evaluation.realtime import LatencySettings, RealTimeExecutor
from lerobot_cape.policy import work
from lerobot_cape.policy.configuration_cape import CapeConfig

ENV_TYPE = "panda_clutter"


@dataclass(kw_only=True)
class EpisodeRecord(EpisodeMetrics):
    """What one benchmark episode produced; one JSON line in the results: the env's record
    (`EpisodeMetrics`: outcome, path length and quality, clearance, limited-step counts) and the run's."""

    study: str
    method: str
    task: str
    overrides: dict  # the study's own settings (planner, swept values)
    inference: dict  # the run's shared settings
    effective: dict  # every inference setting the policy ran with (paper defaults + shared + own)
    first_plan_s: list[float] = field(default_factory=list)
    refinement_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    executed: list[list[float]] | None = None  # TCP positions, only when plans are recorded
    plans: list[list[list[float]]] | None = None  # every planned trajectory's positions
    obstacle_points: list[list[float]] | None = None  # a subsample of the first cloud, for figures
    obstacles: list[dict] | None = None  # the layout's obstacles (kind, position, size, yaw), for figures
    time_to_goal_s: float | None = None  # simulated seconds to success; None unless the episode succeeded
    # Planning time charged (`realtime`, the job's `latency`); None in the synchronous rollout, which charges none.
    latency_mode: str | None = None
    latency_s: list[float] | None = None  # each planner call's latency, simulated seconds
    mean_latency_s: float | None = None
    held_s: float | None = None  # simulated seconds without a new target (before the first plan, past a plan's end)
    latency_periods: float | None = None  # the forced latency in control periods (mode "fixed")
    obstacle_speeds: list[float] | None = None  # m/s of each moving obstacle (None on a static scene)
    # The planning work of the whole episode (`policy.work` counts, summed over its calls), so that a synchronous
    # run's planning can be priced at a latency calibration afterwards (`cape-report --sweeps --calibration`).
    work: dict[str, int] | None = None


def load_policy(policy_path: str | Path, env_cfg, overrides: dict):
    """Loads a `cape` checkpoint with inference-time overrides (planner, guidance_scale, delta, ...);
    a classical planner (`classical.CLASSICAL_PLANNERS`) needs no checkpoint."""
    if overrides.get("planner") in CLASSICAL_PLANNERS:
        return load_classical_policy(overrides, ignored={f.name for f in dataclasses.fields(CapeConfig)})
    cfg = PreTrainedConfig.from_pretrained(policy_path)
    if overrides.get("planner") in DIFFUSION_POLICY_PLANNERS:
        overrides = diffusion_policy_settings(cfg, overrides)
    elif not isinstance(cfg, CapeConfig):
        raise ValueError(f"policy_path: expected a cape checkpoint for planner {overrides.get('planner')!r}, "
                         f"got type {cfg.type!r}")
    fields = {f.name for f in dataclasses.fields(cfg)}
    for name in overrides:
        if name not in fields:
            raise ValueError(f"overrides: expected fields of {type(cfg).__name__}, got {name!r}")
    # A row is its settings alone: every inference field it leaves out runs at the paper's default, not at
    # whatever the checkpoint was saved with. replace() runs the config's __post_init__ checks, which
    # setattr would skip (delta=99 would then run).
    settings = {**inference_defaults(type(cfg)), **overrides}
    cfg = dataclasses.replace(cfg, **settings, pretrained_path=str(policy_path), device="cpu")
    policy = make_policy(cfg, env_cfg=env_cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=str(policy_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    return policy, preprocessor, postprocessor


def diffusion_policy_settings(cfg, overrides: dict) -> dict:
    """A DP row's settings for its `cape_dp_guidance` checkpoint: the guidance fields the run shares (the
    CAPE-only ones, as `delta`, do not apply), and guidance_scale 0 for the row without guidance."""
    if not isinstance(cfg, CapeDPGuidanceConfig):
        raise ValueError(f"policy_path: expected a cape_dp_guidance checkpoint for planner "
                         f"{overrides['planner']!r}, got type {cfg.type!r}")
    # A row's chunk is its training's: LeRobot's U-Net is convolutional and would run another horizon silently.
    named = {k: overrides[k] for k in DP_CHUNK if k in overrides}
    saved = {k: getattr(cfg, k) for k in named}
    if named != saved:
        raise ValueError(f"policy_path: expected a Diffusion Policy checkpoint trained with {named} for planner "
                         f"{overrides['planner']!r} (each chunk is a training of its own), got one with {saved}")
    fields = {f.name for f in dataclasses.fields(CapeDPGuidanceConfig)}
    settings = {k: v for k, v in overrides.items() if k in fields}
    return settings if DIFFUSION_POLICY_PLANNERS[overrides["planner"]] else {**settings, "guidance_scale": 0.0}


def run_job(policy_path: str | Path, job: Job, out_dir: Path, env_kwargs: dict | None = None,
            show_progress: bool = True,
            on_episode: Callable[[EpisodeRecord], None] | None = None) -> list[EpisodeRecord]:
    """Runs every episode of `job`; writes `<out_dir>/episodes/<job>.jsonl` and any videos.

    `show_progress`: a progress bar over the job's episodes. `on_episode(record)` is called once per
    episode of the job as its record is written, resumed ones first (the main job's bar counts them).
    """
    torch.set_num_threads(1)  # jobs run one per core
    env_kwargs = dict(env_kwargs or {})
    if job.settings.get("obstacle_motion") == "observed":  # the velocities the camera's frames show
        env_kwargs["point_cloud_velocity"] = True
    env_cfg = make_env_config(ENV_TYPE, task=job.task, **env_kwargs)
    envs = make_env(env_cfg, n_envs=1)
    env = envs[ENV_TYPE][0]
    policy, preprocessor, postprocessor = load_policy(policy_path, env_cfg, job.settings)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    executor = RealTimeExecutor(LatencySettings.from_config(job.latency)) if job.latency else None
    fps = env.unwrapped.metadata.get("render_fps", 10) if hasattr(env, "unwrapped") else 10

    episodes_path = out_dir / "episodes" / f"{job.name}.jsonl"
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    # An interrupted job keeps its finished episodes (the seeds make a rerun identical) and drops a line
    # cut short by the interruption.
    finished = _finished_records(episodes_path, job.episodes)
    records = [finished[seed] for seed in job.episodes if seed in finished]
    episodes_path.write_text("".join(json.dumps(asdict(record)) + "\n" for record in records))
    progress = tqdm(total=len(job.episodes), initial=len(records), desc=job.name, unit="episode",
                    disable=not show_progress)
    for record in records if on_episode else ():
        on_episode(record)
    with episodes_path.open("a") as log:
        for index, seed in enumerate(job.episodes):
            if seed in finished:
                continue
            render = index < job.videos
            record, frames = _run_episode(env, policy, preprocessor, postprocessor, env_preprocessor,
                                          env_postprocessor, job, seed, render, executor)
            records.append(record)
            log.write(json.dumps(asdict(record)) + "\n")
            log.flush()
            progress.update()
            if on_episode:
                on_episode(record)
            if render:
                video_path = out_dir / "videos" / f"{job.name}-seed{seed}-{record.outcome}.mp4"
                video_path.parent.mkdir(parents=True, exist_ok=True)
                write_video(video_path, frames, fps)
    progress.close()
    env.close()
    return records


def _finished_records(path: Path, seeds) -> dict[int, EpisodeRecord]:
    """The complete records of `seeds` an earlier, interrupted run of the job left in `path`."""
    finished = {}
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            record = EpisodeRecord(**json.loads(line))
        except (json.JSONDecodeError, TypeError):
            continue
        if record.seed in seeds:
            finished[record.seed] = record
    return finished


class _ResetHook(gym.vector.VectorWrapper):
    """Calls `on_reset(env, observation, info)` after each reset. LeRobot's rollout has no hook between
    its reset and the first `select_action` (its `render_callback` gets the env alone, without the
    reset's observation and info), and the OMPL (true geometry) planner needs the layout there."""

    def __init__(self, env: gym.vector.VectorEnv, on_reset: Callable):
        super().__init__(env)
        self.on_reset = on_reset

    def reset(self, *, seed=None, options=None):
        observation, info = self.env.reset(seed=seed, options=options)
        self.on_reset(self.env, observation, info)
        return observation, info

    # VectorWrapper forwards neither; the rollout calls both.
    def call(self, name: str, *args, **kwargs):
        return self.env.call(name, *args, **kwargs)

    def get_attr(self, name: str):
        return self.env.get_attr(name)


class _EpisodeObserver:
    """What one episode's rollout shows the runner: the layout and first cloud at reset, a frame after
    every env update (`render_callback`), the plan after every `select_action`."""

    def __init__(self, policy, render: bool, record_plans: bool):
        self.policy, self.render, self.record_plans = policy, render, record_plans
        self.frames, self.plans = [], []
        self.cloud, self.obstacles, self.started = None, None, None
        self.obstacle_speeds = None

    def on_reset(self, env, observation, info) -> None:
        layout = env.call("layout")[0]
        self.obstacle_speeds = [float(m.speed) for m in layout.moving] if layout.moving else None
        if hasattr(self.policy, "set_scene"):  # the true-geometry planner reads the layout; nothing else does
            self.policy.set_scene(layout, int(info["initial_pose"][0]))
        if self.record_plans:
            self.cloud = observation[ENV_POINT_CLOUD][0][observation[ENV_POINT_CLOUD_MASK][0] > 0.5]
            self.obstacles = [asdict(o) for o in layout.obstacles]
        self.started = time.perf_counter()

    def after_env_update(self, env) -> None:
        if self.render:
            self.frames.append(env.call("render")[0])

    def after_select_action(self, policy) -> None:
        if self.record_plans:
            self.plans.append(policy.planned_trajectory()[0, :, :3].tolist())


def _run_episode(env, policy, preprocessor, postprocessor, env_preprocessor, env_postprocessor,
                 job: Job, seed: int, render: bool, executor: RealTimeExecutor | None = None):
    observer = _EpisodeObserver(policy, render, job.record_plans)
    torch.manual_seed(seed)  # the sampler's noise, so a rerun of an episode gives the same outcome
    # The policy's timing lists span its lifetime; this episode's entries are the ones added below.
    first_plans_before, refinements_before = len(policy.first_plan_wall_times), len(policy.refinement_wall_times)
    latency = {}
    work_before = work.snapshot()
    if executor is None:
        # rollout draws a per-step bar that only SLURM turns off; ours counts episodes, so its bar goes.
        with mock.patch.object(lerobot_eval, "inside_slurm", return_value=True):
            rollout(_ResetHook(env, observer.on_reset), policy, env_preprocessor, env_postprocessor, preprocessor,
                    postprocessor, seeds=[seed], render_callback=observer.after_env_update,
                    predicted_latents_callback=observer.after_select_action)
    else:
        latency = executor.run_episode(
            env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, seed,
            on_reset=observer.on_reset, after_env_update=observer.after_env_update,
            after_plan=observer.after_select_action,
        ).record_fields(executor.settings)
    wall = time.perf_counter() - observer.started
    metrics = env.call("episode_metrics")[0]
    if metrics is None or metrics.seed != seed:
        raise RuntimeError(f"episode_metrics: expected the record of seed {seed}, got {metrics!r}")
    record = EpisodeRecord(
        **asdict(metrics),
        study=job.study,
        method=job.method,
        task=job.task,
        overrides=dict(job.overrides),
        inference=dict(job.inference),
        effective=effective_settings(policy.config),
        first_plan_s=policy.first_plan_wall_times[first_plans_before:],
        refinement_s=policy.refinement_wall_times[refinements_before:],
        wall_s=wall,
        executed=env.call("tcp_path")[0].tolist() if job.record_plans else None,
        plans=observer.plans if job.record_plans else None,
        obstacle_points=(observer.cloud[:: max(1, len(observer.cloud) // 600)].tolist()
                         if job.record_plans else None),
        obstacles=observer.obstacles,
        time_to_goal_s=metrics.steps * CONTROL_PERIOD if metrics.outcome == "success" else None,
        obstacle_speeds=observer.obstacle_speeds,
        work={item: n for item, n in work.since(work_before).items() if n},
        **latency,
    )
    return record, observer.frames
