"""The U-Net's TorchScript trace (`trace_network`, on by default) plans exactly as the eager network does.

It is a speed path only: every test holds its outputs to the eager module's with `torch.equal` (no
tolerance), through whole denoising calls and a policy's rollout steps, after the weights change in place,
and across a deep copy and a save/load round trip; and checks that it is the path planning takes.
"""

import copy

import pytest
import torch

from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.diffusion import PointCloud, TaskContext
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.planning import initial_planning, prior_seeded_refinement

from .helpers import TINY_NETWORK, rollout, task_in_workspace

DEFAULT_SIZE = {name: CapeConfig.__dataclass_fields__[name].default for name in TINY_NETWORK}


def _context(config, batch: int, seed: int) -> TaskContext:
    generator = torch.Generator().manual_seed(seed)
    return TaskContext(start=torch.rand(batch, config.pose_dim, generator=generator) * 2 - 1,
                       goal=torch.rand(batch, config.pose_dim, generator=generator) * 2 - 1,
                       history=torch.rand(batch, config.history_length, config.pose_dim, generator=generator) * 2 - 1)


def _eager_and_traced(model, tau, t, context):
    conditioned = model.condition(context)
    steps = torch.full((tau.shape[0],), t, dtype=torch.long)
    return model.unet(tau, steps, conditioned.network_context), model.eps(tau, t, conditioned)


@pytest.mark.parametrize("size", ["tiny", "default size"])
@pytest.mark.parametrize("batch", [1, 4, 7])
def test_the_trace_equals_the_eager_network_bit_for_bit_at_any_batch_and_step(make_policy, size, batch):
    model = make_policy(**({} if size == "tiny" else DEFAULT_SIZE)).model
    context = _context(model.config, batch, seed=batch)
    tau = torch.randn(batch, model.config.horizon, model.config.pose_dim, generator=torch.Generator().manual_seed(3))
    for mode in (torch.no_grad, torch.inference_mode):
        with mode():
            for t in (model.config.num_diffusion_steps, 5, 1):
                eager, traced = _eager_and_traced(model, tau, t, context)
                assert torch.equal(eager, traced)
    assert len(model.traced_unet._traces) == 1, "planning did not take the traced path"


def test_a_weight_update_in_place_reaches_the_trace(make_policy):
    """Training steps and load_state_dict write the parameters in place; a stale trace would fail here."""
    model = make_policy().model
    context = _context(model.config, 2, seed=1)
    tau = torch.randn(2, model.config.horizon, model.config.pose_dim)
    with torch.no_grad():
        before, _ = _eager_and_traced(model, tau, 3, context)
        state = {k: v + 0.01 * torch.randn_like(v) if v.is_floating_point() and torch.isfinite(v).all() else v
                 for k, v in model.state_dict().items()}
        model.load_state_dict(state)
        eager, traced = _eager_and_traced(model, tau, 3, context)
    assert not torch.equal(before, eager)
    assert torch.equal(eager, traced)


def test_plans_from_noise_and_refinements_are_the_same_with_and_without_the_trace(make_policy):
    plans = {}
    for trace in (False, True):
        policy = make_policy(**DEFAULT_SIZE, trace_network=trace)
        model, denoiser = policy.model, policy.model.denoiser()
        context = _context(model.config, 3, seed=5)
        cloud = PointCloud(torch.rand(3, 64, 3) * 0.4 + torch.tensor([0.3, -0.2, 0.1]),
                           torch.ones(3, 64, dtype=torch.bool))
        torch.manual_seed(11)
        with torch.inference_mode():
            first = initial_planning(denoiser, context, cloud, model.config.horizon)
            refined = prior_seeded_refinement(denoiser, first, 2, 4, context, cloud, "pad")
        plans[trace] = (first, refined)
        assert bool(model.traced_unet._traces) == trace
    assert torch.equal(plans[True][0], plans[False][0])
    assert torch.equal(plans[True][1], plans[False][1])


def test_a_policys_actions_are_the_same_with_and_without_the_trace(make_policy, tiny_dataset_stats):
    actions = {}
    for trace in (False, True):
        policy = make_policy(trace_network=trace)
        torch.manual_seed(2)
        actions[trace] = torch.stack(rollout(policy, task_in_workspace(tiny_dataset_stats, batch=2), steps=6))
        assert bool(policy.model.traced_unet._traces) == trace
    assert torch.equal(actions[True], actions[False])


def test_a_traced_policy_deep_copies_saves_and_loads_like_an_untraced_one(make_policy, tmp_path):
    policy = make_policy()
    context = _context(policy.config, 2, seed=4)
    tau = torch.randn(2, policy.config.horizon, policy.config.pose_dim)
    with torch.no_grad():
        _, traced = _eager_and_traced(policy.model, tau, 2, context)
    keys = set(policy.state_dict())
    assert not any("trace" in key for key in keys)
    copied = copy.deepcopy(policy)
    assert copied.model.traced_unet.unet is copied.model.unet and not copied.model.traced_unet._traces
    policy.save_pretrained(tmp_path)
    loaded = CapePolicy.from_pretrained(tmp_path)
    assert set(loaded.state_dict()) == keys
    with torch.no_grad():
        for other in (copied, loaded):
            eager, again = _eager_and_traced(other.model, tau, 2, context)
            assert torch.equal(again, traced) and torch.equal(eager, traced)


def test_trace_network_must_be_a_bool():
    with pytest.raises(ValueError, match="trace_network: expected true or false, got 'yes'"):
        CapeConfig(trace_network="yes")


def test_a_network_with_a_forward_hook_runs_eagerly_so_the_hook_sees_every_pass(make_policy):
    model = make_policy().model
    context = _context(model.config, 2, seed=6)
    tau = torch.randn(2, model.config.horizon, model.config.pose_dim)
    seen = []
    handle = model.unet.down[0][0].register_forward_hook(lambda module, inputs, output: seen.append(1))
    with torch.no_grad():
        conditioned = model.condition(context)
        hooked = model.eps(tau, 3, conditioned)
        assert len(seen) == 1 and not model.traced_unet._traces
        handle.remove()
        assert torch.equal(model.eps(tau, 3, conditioned), hooked)
    assert len(seen) == 1 and model.traced_unet._traces
