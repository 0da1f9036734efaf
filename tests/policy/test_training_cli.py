"""`lerobot-train --policy.type=cape` trains on a LeRobotDataset of demonstrations and writes a loadable checkpoint."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.policies.factory import make_pre_post_processors

from lerobot_cape.policy.modeling_cape import CapePolicy

from .helpers import TINY_NETWORK, rollout, task_in_workspace

pytestmark = pytest.mark.slow


def _policy_flags() -> list[str]:
    flags = []
    for name, value in TINY_NETWORK.items():
        value = "[" + ",".join(map(str, value)) + "]" if isinstance(value, tuple) else value
        flags.append(f"--policy.{name}={value}")
    return flags


@pytest.fixture(scope="module")
def trained_checkpoint(tiny_dataset_root, tmp_path_factory) -> Path:
    output_dir = tmp_path_factory.mktemp("train") / "run"
    lerobot_train = shutil.which("lerobot-train", path=str(Path(sys.executable).parent))
    command = [
        lerobot_train, "--policy.type=cape", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--dataset.repo_id=local/cape_tiny", f"--dataset.root={tiny_dataset_root}", "--steps=3",
        "--batch_size=8", "--num_workers=0", "--wandb.enable=false", "--save_freq=3", "--log_freq=1",
        f"--output_dir={output_dir}", *_policy_flags(),
    ]
    environment = {**os.environ, "HF_HUB_OFFLINE": "1"}
    result = subprocess.run(command, capture_output=True, text=True, env=environment, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "loss:" in result.stderr + result.stdout
    return output_dir / "checkpoints" / "last" / "pretrained_model"


def test_lerobot_train_writes_a_checkpoint_that_from_pretrained_loads(trained_checkpoint, tiny_dataset_stats):
    policy = CapePolicy.from_pretrained(trained_checkpoint)
    assert policy.config.horizon == TINY_NETWORK["horizon"]
    assert policy.config.guidance_scale == 0.2 and policy.config.planner == "cape"
    torch.testing.assert_close(policy.model.action_min, torch.as_tensor(tiny_dataset_stats["action"]["min"]).float())


def test_the_trained_checkpoint_plans_through_its_saved_processors(trained_checkpoint, tiny_dataset_stats):
    policy = CapePolicy.from_pretrained(trained_checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(trained_checkpoint))
    observation = task_in_workspace(tiny_dataset_stats, batch=2)
    with torch.inference_mode():
        action = postprocessor(policy.select_action(preprocessor(dict(observation))))
    assert action.shape == (2, 9) and torch.isfinite(action).all()
    plan = policy.planned_trajectory()
    torch.testing.assert_close(plan[:, 0], observation["observation.state"], atol=1e-5, rtol=0)
    torch.testing.assert_close(plan[:, -1], observation["observation.goal"], atol=1e-5, rtol=0)
    assert len(rollout(policy, observation, steps=3)) == 3
