"""The learning-rate schedule lerobot-train builds from the config's presets."""

import pytest
import torch

from lerobot_cape.policy.configuration_cape import CapeConfig


def test_default_is_the_papers_constant_learning_rate():
    config = CapeConfig()
    assert config.get_optimizer_preset().lr == 1e-4
    assert config.get_scheduler_preset() is None


def test_warmup_steps_select_cosine_annealing_to_zero():
    config = CapeConfig(optimizer_lr=1e-3, scheduler_warmup_steps=2)
    parameter = torch.nn.Parameter(torch.zeros(1))
    optimizer = config.get_optimizer_preset().build([parameter])
    scheduler = config.get_scheduler_preset().build(optimizer, num_training_steps=10)
    rates = []
    for _ in range(10):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == 0.0 and rates[1] == pytest.approx(5e-4) and rates[2] == pytest.approx(1e-3)
    assert all(a >= b for a, b in zip(rates[2:], rates[3:], strict=False))
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.0)


def test_negative_warmup_is_refused():
    with pytest.raises(ValueError, match="scheduler_warmup_steps"):
        CapeConfig(scheduler_warmup_steps=-1)
