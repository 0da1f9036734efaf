"""The collision cost: sum over waypoints of max(0, r + eps - d(p)), in metres, ignoring masked points."""

import pytest
import torch

from lerobot_cape.policy.collision_cost import SphereCollisionCost, nearest_obstacle_distance
from lerobot_cape.policy.diffusion import PointCloud


def _cost() -> SphereCollisionCost:
    return SphereCollisionCost(sphere_radius=0.08, safety_margin=0.06, positions_in_metres=lambda tau: tau[..., :3])


def _trajectory(*positions) -> torch.Tensor:
    tau = torch.zeros(1, len(positions), 9)
    tau[0, :, :3] = torch.tensor(positions)
    return tau


def _cloud(*points, mask=None) -> PointCloud:
    points = torch.tensor([points], dtype=torch.float32)
    mask = torch.ones(points.shape[:2], dtype=torch.bool) if mask is None else torch.tensor([mask])
    return PointCloud(points, mask)


def test_cost_is_the_penetration_of_the_safety_sphere_summed_over_waypoints():
    tau = _trajectory([0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [1.0, 0.0, 0.0])
    cost = _cost()(tau, _cloud([0.0, 0.0, 0.0]))
    torch.testing.assert_close(cost, torch.tensor([0.14 + 0.04]))


def test_masked_points_are_ignored():
    tau = _trajectory([0.0, 0.0, 0.0])
    cost = _cost()(tau, _cloud([0.0, 0.0, 0.0], [5.0, 5.0, 5.0], mask=[False, True]))
    torch.testing.assert_close(cost, torch.tensor([0.0]))


def test_empty_cloud_costs_nothing_and_gives_no_gradient():
    tau = _trajectory([0.0, 0.0, 0.0]).requires_grad_(True)
    for cloud in (_cloud([0.0, 0.0, 0.0], mask=[False]), PointCloud(torch.zeros(1, 0, 3), torch.zeros(1, 0, dtype=torch.bool))):
        cost = _cost()(tau, cloud)
        (gradient,) = torch.autograd.grad(cost.sum(), tau)
        assert cost.item() == 0.0
        assert torch.count_nonzero(gradient) == 0


def test_cost_gradient_points_towards_the_obstacle_so_descending_it_moves_away():
    tau = _trajectory([0.05, 0.0, 0.0]).requires_grad_(True)
    cost = _cost()(tau, _cloud([0.0, 0.0, 0.0], [2.0, 0.0, 0.0]))
    (gradient,) = torch.autograd.grad(cost.sum(), tau)
    torch.testing.assert_close(gradient[0, 0, :3], torch.tensor([-1.0, 0.0, 0.0]))


def test_thousands_of_points_are_handled_per_batch_element():
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(2, 4096, 3, generator=generator)
    mask = torch.ones(2, 4096, dtype=torch.bool)
    mask[1] = False
    tau = torch.rand(2, 32, 9, generator=generator)
    cost = _cost()(tau, PointCloud(points, mask))
    assert cost[0] > 0 and cost[1] == 0


def test_nearest_point_index_finds_the_brute_force_nearest_real_point_and_repeated_rows_share_trees():
    from lerobot_cape.policy.nearest import NearestPointIndex

    generator = torch.Generator().manual_seed(0)
    points = torch.rand(3, 500, 3, generator=generator)
    mask = torch.rand(3, 500, generator=generator) > 0.3
    mask[2] = False  # a row without real points
    centres = torch.rand(3, 64, 3, generator=generator)
    index = NearestPointIndex(points, mask)
    found = index.query(centres)
    far = torch.where(mask.unsqueeze(-1), points, torch.full_like(points, 1e3))
    brute = torch.cdist(centres.double(), far.double()).argmin(dim=-1)
    assert torch.equal(found[:2], brute[:2]) and bool(mask[0, found[0]].all())
    assert torch.equal(found[2], torch.zeros(64, dtype=torch.long))
    repeated = index.repeated(2)
    assert torch.equal(repeated.query(centres.repeat_interleave(2, dim=0))[::2], found)
    assert repeated._trees is index._trees
    with pytest.raises(ValueError, match="centres: expected 6 rows"):
        repeated.query(centres)
    diverged = centres.clone()
    diverged[0, :3] = torch.nan
    assert torch.equal(index.query(diverged)[:, 3:], found[:, 3:])
    assert torch.isnan(nearest_obstacle_distance(diverged, PointCloud(points, mask))[0, :3]).all()


def test_a_bounded_nearest_point_search_gives_the_same_costs_and_marks_only_far_queries():
    from lerobot_cape.policy.nearest import NearestPointIndex

    generator = torch.Generator().manual_seed(1)
    points = torch.rand(2, 400, 3, generator=generator)
    mask = torch.ones(2, 400, dtype=torch.bool)
    centres = torch.rand(2, 128, 3, generator=generator) * 1.4 - 0.2  # some inside the cloud, some outside
    index = NearestPointIndex(points, mask)
    exact = index.query(centres)
    bounded = index.query(centres, within=0.05)
    distance = torch.linalg.vector_norm(centres - points.gather(1, exact.unsqueeze(-1).expand(-1, -1, 3)), dim=-1)
    near = distance < 0.05
    assert near.any() and (~near).any()
    assert torch.equal(bounded[near], exact[near]) and bool((bounded[~near] == -1).all())
    # The cost built on it (max(0, r - d) with r within the bound) is unchanged, gradient included.
    cloud = PointCloud(points, mask)
    for within in (None, 0.05):
        tau = centres.clone().requires_grad_(True)
        cost = torch.relu(0.05 - nearest_obstacle_distance(tau, cloud, within=within)).sum()
        cost.backward()
        if within is None:
            reference, reference_gradient = cost.detach(), tau.grad.clone()
    assert torch.equal(cost.detach(), reference) and torch.equal(tau.grad, reference_gradient)


def test_with_points_per_segment_the_cost_sees_an_obstacle_between_two_far_waypoints_and_pushes_both():
    # waypoints 0.6 m apart, an obstacle midway: the waypoints alone are clear of it
    tau = _trajectory([0.0, 0.0, 0.0], [0.6, 0.0, 0.0]).requires_grad_(True)
    cloud = _cloud([0.3, 0.05, 0.0])
    assert _cost()(tau, cloud).item() == 0.0
    sampled = SphereCollisionCost(sphere_radius=0.08, safety_margin=0.06, positions_in_metres=lambda tau: tau[..., :3],
                                  points_per_segment=2)
    cost = sampled(tau, cloud)
    # the midpoint (0.3, 0, 0) is 0.05 m from the point: 0.14 - 0.05 of penetration, over the 2 samples per segment
    torch.testing.assert_close(cost, torch.tensor([(0.14 - 0.05) / 2]))
    (gradient,) = torch.autograd.grad(cost.sum(), tau)
    # descending it moves both ends of the segment away from the point (-y), each by half the midpoint's share
    torch.testing.assert_close(gradient[0, :, 1], torch.tensor([0.25, 0.25]))


def test_points_per_segment_leaves_the_cost_of_finely_spaced_waypoints_nearly_unchanged():
    tau = _trajectory(*[[0.01 * i, 0.0, 0.0] for i in range(30)])
    cloud = _cloud([0.15, 0.1, 0.0])
    at_waypoints = _cost()(tau, cloud)
    sampled = SphereCollisionCost(sphere_radius=0.08, safety_margin=0.06, positions_in_metres=lambda tau: tau[..., :3],
                                  points_per_segment=3)(tau, cloud)
    torch.testing.assert_close(sampled, at_waypoints, rtol=0.02, atol=1e-4)


@pytest.mark.parametrize("value", [0, -2, 1.5, True])
def test_a_bad_guidance_points_per_segment_is_refused_by_name(value):
    from lerobot_cape.policy.configuration_cape import CapeConfig

    with pytest.raises(ValueError, match="guidance_points_per_segment: expected an integer >= 1"):
        CapeConfig(guidance_points_per_segment=value)


def test_a_policy_with_points_per_segment_costs_its_plans_along_their_segments(make_policy):
    policy = make_policy(guidance_points_per_segment=3)
    assert policy.model.collision_cost.points_per_segment == 3
    assert make_policy().model.collision_cost.points_per_segment == 1  # the paper's: the waypoints alone
