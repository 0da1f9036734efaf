"""The context's encoding and keys/values, computed once per denoising call, change no value bit.

`CapeModel.condition` computes O's tokens and every cross-attention's keys and values once for the steps
of a call; these tests hold the network given them to the network computing them at every evaluation,
with `torch.equal` (no tolerance), and guided denoising with and without them to the same plan.
"""

import pytest
import torch

from lerobot_cape.policy import work
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.diffusion import PointCloud, TaskContext, guided_denoising
from lerobot_cape.policy.planning import prior_seeded_refinement

from .helpers import TINY_NETWORK

# The tests' tiny network, and the default-size one (every size the tiny one overrides back to its default).
CONFIGS = {"tiny": {}, "default size": {name: CapeConfig.__dataclass_fields__[name].default for name in TINY_NETWORK}}


def _context(model, batch: int, seed: int) -> TaskContext:
    generator = torch.Generator().manual_seed(seed)
    c = model.config
    return TaskContext(start=torch.rand(batch, c.pose_dim, generator=generator) * 2 - 1,
                       goal=torch.rand(batch, c.pose_dim, generator=generator) * 2 - 1,
                       history=torch.rand(batch, c.history_length, c.pose_dim, generator=generator) * 2 - 1)


@pytest.fixture(params=list(CONFIGS))
def model(request, make_policy):
    return make_policy(**CONFIGS[request.param]).model


@pytest.mark.parametrize("batch", [1, 4])
def test_the_conditioned_network_equals_the_network_bit_for_bit_at_every_step(model, batch):
    context = _context(model, batch, seed=batch)
    tau = torch.randn(batch, model.config.horizon, model.config.pose_dim, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        conditioned = model.condition(context)
        assert conditioned.network_context is not None and context.network_context is None
        for t in (model.config.num_diffusion_steps, 5, 2, 1):
            assert torch.equal(model.eps(tau, t, conditioned), model.eps(tau, t, context))


def test_the_conditioned_network_is_conditioned_on_its_own_context(model):
    """A cache of the wrong context (another task's, or one row's for the batch) would fail here."""
    first, second = _context(model, 2, seed=1), _context(model, 2, seed=2)
    tau = torch.randn(2, model.config.horizon, model.config.pose_dim)
    with torch.no_grad():
        conditioned = model.condition(first)
        assert torch.equal(model.eps(tau, 3, model.condition(second)), model.eps(tau, 3, second))
        assert torch.equal(model.eps(tau, 3, conditioned), model.eps(tau, 3, first))
        assert not torch.equal(model.eps(tau, 3, conditioned), model.eps(tau, 3, second))


def test_guided_denoising_plans_the_same_with_and_without_the_cache_and_counts_the_same_work(make_policy):
    policy = make_policy(**CONFIGS["default size"])
    model, denoiser = policy.model, policy.model.denoiser()
    context = _context(model, 3, seed=5)
    cloud = PointCloud(torch.rand(3, 64, 3) * 0.4 + torch.tensor([0.3, -0.2, 0.1]), torch.ones(3, 64, dtype=torch.bool))
    tau_T = torch.randn(3, model.config.horizon, model.config.pose_dim)
    plans, counts = {}, {}
    for cached in (False, True):
        torch.manual_seed(11)
        before = work.snapshot()
        with torch.inference_mode():
            plans[cached] = guided_denoising(
                tau_T, model.config.num_diffusion_steps, denoiser.chi, context, model.eps, cloud, denoiser.cost,
                denoiser.guidance_scale, denoiser.schedule, clip_denoised=denoiser.clip_denoised,
                gradient_preconditioner=denoiser.gradient_preconditioner,
                condition=model.condition if cached else None)
        counts[cached] = work.since(before)
    assert torch.equal(plans[True], plans[False])
    assert counts[True]["network_calls"] == counts[False]["network_calls"] == model.config.num_diffusion_steps
    assert counts[True]["network_rows"] == counts[False]["network_rows"] == 3 * model.config.num_diffusion_steps


def test_the_policys_denoiser_encodes_the_context_once_per_call_and_runs_the_network_once_per_step(make_policy):
    policy = make_policy()
    model = policy.model
    encodings, passes = [], []
    model.context_encoder.register_forward_hook(lambda module, inputs, output: encodings.append(1))
    model.unet.register_forward_hook(lambda module, inputs, output: passes.append(1))
    context = _context(model, 1, seed=3)
    cloud = PointCloud(torch.zeros(1, 4, 3), torch.zeros(1, 4, dtype=torch.bool))
    prior = torch.rand(1, model.config.horizon, model.config.pose_dim) * 2 - 1
    with torch.inference_mode():
        prior_seeded_refinement(model.denoiser(), prior, model.config.m, model.config.delta, context, cloud)
    assert (len(encodings), len(passes)) == (1, model.config.delta)


def test_training_still_takes_the_gradient_through_the_context(make_policy):
    """The training path (`eps`, via `forward`) computes the keys and values in the graph, as before."""
    model = make_policy(**CONFIGS["tiny"]).model.train()
    context = _context(model, 2, seed=4)
    tau = torch.randn(2, model.config.horizon, model.config.pose_dim)
    model.eps(tau, torch.tensor([3, 7]), context).square().sum().backward()
    assert model.context_encoder.slot_embedding.grad.abs().sum() > 0
    assert all(attention.to_key_value.weight.grad.abs().sum() > 0
               for attention in [model.unet.mid_attention, *(layer[1] for layer in model.unet.down)])


def test_a_trajectory_batch_other_than_the_contexts_is_refused_not_broadcast(make_policy):
    model = make_policy().model
    context = _context(model, 1, seed=3)
    tau = torch.randn(4, model.config.horizon, model.config.pose_dim)
    with torch.no_grad():
        for given in (context, model.condition(context)):  # computed at every evaluation, or cached
            with pytest.raises(ValueError, match=r"tau: expected a batch of 1 trajectories \(the context's\), got 4"):
                model.eps(tau, 3, given)
