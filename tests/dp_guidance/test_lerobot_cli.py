"""LeRobot's own CLIs end to end: `lerobot-train --policy.type=diffusion`, then `lerobot-eval` of its guided checkpoint."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from lerobot_cape.constants import ACTION
from lerobot_cape.dp_guidance.checkpoint import write_guided_checkpoint
from lerobot_cape.dp_guidance.modeling_cape_dp_guidance import CapeDPGuidancePolicy
from lerobot_cape.envs.metrics import read_metrics

pytestmark = pytest.mark.slow

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "train_dp.json"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}


def _cli(name: str) -> str:
    return shutil.which(name, path=str(Path(sys.executable).parent))


@pytest.fixture(scope="module")
def dp_checkpoint(tiny_dp_dataset_root, tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("train_dp") / "run"
    command = [
        _cli("lerobot-train"),
        f"--config_path={CONFIG}",
        "--dataset.repo_id=local/cape_tiny_dp",
        f"--dataset.root={tiny_dp_dataset_root}",
        "--policy.down_dims=[8,16,32]",
        "--policy.diffusion_step_embed_dim=8",
        "--steps=2",
        "--batch_size=4",
        "--num_workers=0",
        "--save_freq=2",
        "--log_freq=1",
        f"--output_dir={output_dir}",
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "loss:" in result.stderr + result.stdout
    return output_dir / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_writes_a_stock_diffusion_checkpoint_that_the_guided_policy_loads(dp_checkpoint):
    assert json.loads((dp_checkpoint / "config.json").read_text())["type"] == "diffusion"
    policy = CapeDPGuidancePolicy.from_pretrained(dp_checkpoint)
    assert (
        policy.config.horizon == 64 and policy.config.n_obs_steps == 2 and policy.config.n_action_steps == 32
    )
    assert torch.isfinite(policy.diffusion.action_min).all()
    assert set(policy.config.input_features) == {"observation.state", "observation.environment_state"}
    assert ACTION in policy.config.output_features


def test_lerobot_eval_runs_two_guided_episodes_on_the_clutter_env(dp_checkpoint, tmp_path):
    guided = write_guided_checkpoint(dp_checkpoint, tmp_path / "guided")
    metrics, output = tmp_path / "metrics.jsonl", tmp_path / "eval"
    command = [
        _cli("lerobot-eval"),
        f"--policy.path={guided}",
        "--policy.device=cpu",
        "--policy.guidance_space=metric",
        "--policy.guidance_scale=0.05",
        "--env.type=panda_clutter",
        "--env.task=concept_full",
        "--env.max_episode_steps=4",
        f"--env.metrics_path={metrics}",
        "--env.render_height=96",
        "--env.render_width=128",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--seed=0",
        f"--output_dir={output}",
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((output / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
    assert sorted(r["seed"] for r in read_metrics(metrics)) == [0, 1]
