"""Runs benchmark episodes of one method on one cell and records every outcome.

Built on LeRobot's own machinery (`make_env_config`/`make_env`, `make_policy`,
`make_pre_post_processors`, `preprocess_observation`) rather than `lerobot-eval`, because the table
needs per-episode collision and non-completion outcomes and per-refinement wall times, which
`eval_info.json` cannot carry. The loop mirrors `lerobot.scripts.lerobot_eval.rollout`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.io_utils import write_video

from lerobot_cape.constants import ACTION, ENV_POINT_CLOUD, ENV_POINT_CLOUD_MASK, ENV_STATE, TASK_DESCRIPTION
from lerobot_cape.evaluation.methods import Job

ENV_TYPE = "panda_clutter"


@dataclass
class EpisodeRecord:
    """What one benchmark episode produced; one JSON line in the results."""

    study: str
    method: str
    task: str
    seed: int
    overrides: dict  # the study's own settings (planner, swept values)
    inference: dict  # the run's shared settings
    outcome: str  # "success" | "collision" | "not_completed"
    steps: int
    hand_collision: bool
    min_clearance: float
    path_length: float
    first_plan_s: list[float] = field(default_factory=list)
    refinement_s: list[float] = field(default_factory=list)
    wall_s: float = 0.0
    executed: list[list[float]] | None = None  # TCP positions, only when plans are recorded
    plans: list[list[list[float]]] | None = None  # every planned trajectory's positions
    obstacle_points: list[list[float]] | None = None  # a subsample of the first cloud, for figures
    obstacles: list[dict] | None = None  # the layout's obstacles (kind, position, size, yaw), for figures


def load_policy(policy_path: str | Path, env_cfg, overrides: dict):
    """Loads a `cape` checkpoint with inference-time overrides (planner, guidance_scale, delta, ...)."""
    cfg = PreTrainedConfig.from_pretrained(policy_path)
    for name, value in overrides.items():
        if not hasattr(cfg, name):
            raise ValueError(f"overrides: {name!r} is not a field of {type(cfg).__name__}")
        setattr(cfg, name, value)
    cfg.pretrained_path = str(policy_path)
    cfg.device = "cpu"
    policy = make_policy(cfg, env_cfg=env_cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=str(policy_path),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    return policy, preprocessor, postprocessor


def _final_value(info: dict, key: str):
    """A finished sub-env's terminal info, as Gymnasium's same-step autoreset reports it."""
    source = info.get("final_info", info)
    value = source[key]
    return value[0] if isinstance(value, np.ndarray | list) else value


def run_job(policy_path: str | Path, job: Job, out_dir: Path, env_kwargs: dict | None = None) -> list[EpisodeRecord]:
    """Runs every episode of `job`; writes `<out_dir>/episodes/<job>.jsonl` and any videos."""
    torch.set_num_threads(1)  # jobs run one per core
    env_cfg = make_env_config(ENV_TYPE, task=job.task, **(env_kwargs or {}))
    envs = make_env(env_cfg, n_envs=1)
    env = envs[ENV_TYPE][0]
    policy, preprocessor, postprocessor = load_policy(policy_path, env_cfg, job.settings)
    env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    fps = env.unwrapped.metadata.get("render_fps", 10) if hasattr(env, "unwrapped") else 10

    records = []
    episodes_path = out_dir / "episodes" / f"{job.name}.jsonl"
    episodes_path.parent.mkdir(parents=True, exist_ok=True)
    with episodes_path.open("w") as log:
        for index, seed in enumerate(job.episodes):
            render = index < job.videos
            record, frames = _run_episode(env, policy, preprocessor, postprocessor, env_preprocessor,
                                          env_postprocessor, job, seed, render)
            records.append(record)
            log.write(json.dumps(asdict(record)) + "\n")
            log.flush()
            if render:
                video_path = out_dir / "videos" / f"{job.name}-seed{seed}-{record.outcome}.mp4"
                video_path.parent.mkdir(parents=True, exist_ok=True)
                write_video(video_path, frames, fps)
    env.close()
    return records


def _run_episode(env, policy, preprocessor, postprocessor, env_preprocessor, env_postprocessor,
                 job: Job, seed: int, render: bool):
    policy.reset()
    torch.manual_seed(seed)  # the sampler's noise, so a rerun of an episode gives the same outcome
    # The policy's timing lists span its lifetime; this episode's entries are the ones added below.
    first_plans_before, refinements_before = len(policy.first_plan_wall_times), len(policy.refinement_wall_times)
    observation, info = env.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
    frames = [env.call("render")[0]] if render else []
    positions = [observation[ENV_STATE][0, :3].copy()]
    cloud = observation[ENV_POINT_CLOUD][0][observation[ENV_POINT_CLOUD_MASK][0] > 0.5]
    obstacles = [asdict(o) for o in env.call("layout")[0].obstacles] if job.record_plans else None
    plans = []
    max_steps = env.call("_max_episode_steps")[0]
    started = time.perf_counter()
    outcome, hand_collision, min_clearance, steps = "not_completed", False, float("inf"), 0
    for steps in range(1, max_steps + 1):
        batch = preprocess_observation(observation)
        batch["task"] = [TASK_DESCRIPTION]
        batch = preprocessor(env_preprocessor(batch))
        with torch.inference_mode():
            action = policy.select_action(batch)
        action = env_postprocessor({ACTION: postprocessor(action)})[ACTION]
        if job.record_plans:
            plans.append(policy.planned_trajectory()[0, :, :3].tolist())
        observation, _, terminated, truncated, info = env.step(action.cpu().numpy())
        if render:
            frames.append(env.call("render")[0])
        if not (terminated[0] or truncated[0]):
            positions.append(observation[ENV_STATE][0, :3].copy())
            continue
        # Same-step autoreset: `observation` already belongs to the next episode.
        positions.append(np.asarray(info["final_obs"][0][ENV_STATE][:3]))
        outcome = str(_final_value(info, "outcome"))
        hand_collision = bool(_final_value(info, "hand_collision"))
        min_clearance = float(_final_value(info, "min_clearance"))
        if outcome == "running":  # truncated at the horizon without collision
            outcome = "not_completed"
        break
    wall = time.perf_counter() - started
    first_plan = policy.first_plan_wall_times[first_plans_before:]
    refinements = policy.refinement_wall_times[refinements_before:]
    path = np.asarray(positions)
    record = EpisodeRecord(
        study=job.study,
        method=job.method,
        task=job.task,
        seed=seed,
        overrides=dict(job.overrides),
        inference=dict(job.inference),
        outcome=outcome,
        steps=steps,
        hand_collision=hand_collision,
        min_clearance=min_clearance,
        path_length=float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0,
        first_plan_s=first_plan,
        refinement_s=refinements,
        wall_s=wall,
        executed=[p.tolist() for p in positions] if job.record_plans else None,
        plans=plans if job.record_plans else None,
        obstacle_points=cloud[:: max(1, len(cloud) // 600)].tolist() if job.record_plans else None,
        obstacles=obstacles,
    )
    return record, frames
