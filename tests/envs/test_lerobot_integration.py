"""The `panda_clutter` LeRobot env type: features, vector envs (sync and async), and a real lerobot-eval run."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, env_to_policy_features, preprocess_observation

import lerobot_cape  # noqa: F401  (registers `panda_clutter` and `cape`)
from lerobot_cape.constants import (
    ACTION,
    OBS_GOAL,
    OBS_POINT_CLOUD,
    OBS_POINT_CLOUD_MASK,
    OBS_STATE,
    POSE_DIM,
)
from lerobot_cape.envs.metrics import read_metrics


def test_env_features_map_to_the_policy_keys_with_a_non_normalised_point_cloud():
    cfg = make_env_config("panda_clutter", task="hard_wrist", point_cloud_size=1024)
    assert cfg.gym_id == "lerobot_cape/PandaClutter-Hard-Wrist-v0"
    features = env_to_policy_features(cfg)
    assert features[OBS_STATE] == PolicyFeature(FeatureType.STATE, (POSE_DIM,))
    assert features[OBS_GOAL] == PolicyFeature(FeatureType.STATE, (POSE_DIM,))
    assert features[ACTION] == PolicyFeature(FeatureType.ACTION, (POSE_DIM,))
    assert features[OBS_POINT_CLOUD] == PolicyFeature(FeatureType.ENV, (1024, 3))
    assert features[OBS_POINT_CLOUD_MASK] == PolicyFeature(FeatureType.ENV, (1024,))
    with pytest.raises(ValueError, match="task"):
        make_env_config("panda_clutter", task="hard")


@pytest.mark.parametrize("use_async", [False, True])
def test_make_env_vector_envs_run_seeded_episodes_to_the_configured_horizon(use_async, tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    cfg = make_env_config("panda_clutter", task="concept_full", max_episode_steps=3, metrics_path=str(metrics))
    env = make_env(cfg, n_envs=2, use_async_envs=use_async)["panda_clutter"][0]
    assert env.call("_max_episode_steps") == (3, 3)
    observation, _ = env.reset(seed=[5, 6], options={NEW_ROLLOUT_OPTION: True})
    batch = preprocess_observation(observation)
    assert batch[OBS_STATE].shape == (2, 9) and batch[OBS_POINT_CLOUD].shape == (2, 2048, 3)
    assert batch["observation.goal"].dtype == torch.float32
    for step in range(4):  # one step past the horizon: the frozen sub-envs start no extra episode
        observation, _, terminated, truncated, info = env.step(observation["agent_pos"])
        if step == 2:
            assert truncated.all() and list(info["final_info"]["outcome"]) == ["not_completed"] * 2
    env.close()
    records = read_metrics(metrics)
    assert sorted((r["seed"], r["layout"], r["initial_pose"]) for r in records) == [(5, 1, 0), (6, 1, 1)]


def _tiny_cape_checkpoint(directory):
    """A randomly initialised tiny `cape` policy with workspace-sized action statistics, saved as lerobot-eval loads it."""
    from lerobot_cape.policy.configuration_cape import CapeConfig
    from lerobot_cape.policy.modeling_cape import CapePolicy
    from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

    config = CapeConfig(
        device="cpu", push_to_hub=False, horizon=16, history_length=4, max_demonstration_length=24,
        unet_base_dim=8, unet_dim_mults=(1, 2), context_dim=16, attention_heads=2, time_embed_dim=16,
        num_diffusion_steps=10, chi=5, delta=2, m=2,
    )
    pose = PolicyFeature(type=FeatureType.STATE, shape=(POSE_DIM,))
    config.input_features = {OBS_STATE: pose, OBS_GOAL: pose}
    config.output_features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(POSE_DIM,))}
    stats = {
        ACTION: {
            "min": np.r_[0.25, -0.45, 0.0, -np.ones(6)].astype(np.float32),
            "max": np.r_[0.75, 0.45, 0.35, np.ones(6)].astype(np.float32),
        }
    }
    torch.manual_seed(0)
    CapePolicy(config, dataset_stats=stats).save_pretrained(directory)
    for pipeline in make_cape_pre_post_processors(config, dataset_stats=stats):
        pipeline.save_pretrained(directory)


@pytest.mark.slow
def test_lerobot_eval_runs_two_episodes_with_async_envs_and_writes_videos_and_metrics(tmp_path):
    checkpoint, output = tmp_path / "policy", tmp_path / "eval"
    _tiny_cape_checkpoint(checkpoint)
    metrics = tmp_path / "metrics.jsonl"
    command = [
        os.path.join(os.path.dirname(sys.executable), "lerobot-eval"),
        f"--policy.path={checkpoint}", "--policy.device=cpu",
        "--env.type=panda_clutter", "--env.task=concept_wrist", "--env.max_episode_steps=6",
        f"--env.metrics_path={metrics}", "--env.render_height=96", "--env.render_width=128",
        "--eval.n_episodes=2", "--eval.batch_size=2", "--eval.use_async_envs=true",
        "--seed=0", f"--output_dir={output}",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=300, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    info = json.loads((output / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    videos = sorted((output / "videos" / "panda_clutter_0").glob("eval_episode_*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)
    records = read_metrics(metrics)
    assert sorted(r["seed"] for r in records) == [0, 1]
    assert {r["regime"] for r in records} == {"wrist"}


@pytest.mark.slow
def test_lerobot_eval_hands_a_policy_with_observed_motion_the_wrist_cameras_point_velocities(tmp_path):
    checkpoint = tmp_path / "policy"
    _tiny_cape_checkpoint(checkpoint)

    def lerobot_eval(*extra):
        command = [
            os.path.join(os.path.dirname(sys.executable), "lerobot-eval"),
            f"--policy.path={checkpoint}", "--policy.device=cpu", "--policy.obstacle_motion=observed",
            "--env.type=panda_clutter", "--env.task=crossing_wrist", "--env.max_episode_steps=4",
            "--env.render_height=96", "--env.render_width=128", "--eval.n_episodes=1", "--eval.batch_size=1",
            "--seed=0", f"--output_dir={tmp_path / ('eval' + str(len(extra)))}", *extra,
        ]
        return subprocess.run(command, capture_output=True, text=True, timeout=300,
                              env={**os.environ, "HF_HUB_OFFLINE": "1"})

    result = lerobot_eval("--env.point_cloud_velocity=true")
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((tmp_path / "eval1" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
    # Without the env's velocities the policy refuses by the key's name, not with a shape error deep inside.
    missing = lerobot_eval()
    assert missing.returncode != 0
    assert "observation.point_cloud_velocity: expected a tensor of shape (1, 2048, 3) with obstacle_motion" in missing.stderr
