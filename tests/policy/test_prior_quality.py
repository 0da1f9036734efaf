"""Beyond the paper: the hand's spheres, the prior-quality check, its escalation ladder, best-of-K plans,
and the paper's planners left exactly as they were."""

import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from lerobot_cape.constants import ACTION, OBS_GOAL, OBS_STATE
from lerobot_cape.policy.collision_cost import HAND_SPHERES, LINK7_SPHERES, SphereCollisionCost
from lerobot_cape.policy.diffusion import PointCloud, guidance_gradient
from lerobot_cape.policy.modeling_cape import CapePolicy
from lerobot_cape.policy.planning import (
    EscalationLadder,
    PriorQualityCheck,
    batched_candidates,
    best_of_candidates,
)
from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    arm_qpos_indices,
    hand_geom_ids,
    load_panda_scene,
    robot_geom_ids,
)
from lerobot_cape.rotations import matrix_to_rot6d

from .helpers import NetworkPassCounter, task_in_workspace, tiny_config

# Gripper pointing down, fingers across y: the TCP frame's z is the world's -z.
DOWN = torch.tensor(matrix_to_rot6d(np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])),
                    dtype=torch.float32)
# The box of the reference outputs: a workspace like the benchmark's (metres).
STATS = {ACTION: {"min": torch.tensor([0.2, -0.4, 0.0] + [-1.0] * 6),
                  "max": torch.tensor([0.8, 0.4, 0.3] + [1.0] * 6),
                  "mean": torch.tensor([0.5, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0])}}
REFERENCE = Path(__file__).parent / "data" / "paper_planners_reference.json"


def _identity(tau):
    return tau


def _check(points_per_segment: int = 4, waypoints: int = 4, margin: float = 0.0) -> PriorQualityCheck:
    cost = SphereCollisionCost(0.08, 0.03, positions_in_metres=lambda t: t[..., :3], poses_in_world=_identity,
                               geometry="hand")
    return PriorQualityCheck(cost, _identity, waypoints, points_per_segment, margin)


def _straight_plan(start, end, waypoints: int = 8) -> torch.Tensor:
    s = torch.linspace(0.0, 1.0, waypoints).unsqueeze(1)
    positions = torch.tensor(start) + s * (torch.tensor(end) - torch.tensor(start))
    return torch.cat([positions, DOWN.expand(waypoints, -1)], dim=1).unsqueeze(0)


def _wall(x: float, y: float = 0.0) -> PointCloud:
    """A 4 cm wide, 20 cm tall post of points in the plane x = `x`, around the plan's height (0.2 m)."""
    ys, zs = torch.meshgrid(torch.linspace(-0.02, 0.02, 5) + y, torch.linspace(0.12, 0.32, 21), indexing="ij")
    points = torch.stack([torch.full_like(ys, x), ys, zs], dim=-1).reshape(1, -1, 3)
    return PointCloud(points, torch.ones(points.shape[:2], dtype=torch.bool))


def test_the_check_fires_on_a_plan_through_an_obstacle_between_its_waypoints_and_not_on_a_clear_one():
    plan = _straight_plan([0.0, 0.0, 0.2], [1.75, 0.0, 0.2])  # waypoints 0.25 m apart
    through = _wall(0.125)  # halfway between waypoints 0 and 1: both waypoints are clear of it
    aside = _wall(0.125, y=0.3)
    assert _check().fires(plan, through).item()
    assert not _check().fires(plan, aside).item()
    # Checking the waypoints alone would miss it: the segments are what the controller follows.
    assert not _check(points_per_segment=1).fires(plan, through).item()


def test_the_check_leaves_a_collision_beyond_its_prefix_to_later_refinements():
    plan = _straight_plan([0.0, 0.0, 0.2], [1.75, 0.0, 0.2])
    far = _wall(1.375)  # between waypoints 5 and 6
    assert not _check(waypoints=4).fires(plan, far).item()
    assert _check(waypoints=7).fires(plan, far).item()


def test_the_hand_spheres_turn_with_the_waypoints_rotation():
    cost = SphereCollisionCost(0.08, 0.0, positions_in_metres=lambda t: t[..., :3], poses_in_world=_identity,
                               geometry="hand")
    down = _straight_plan([0.0, 0.0, 0.2], [0.0, 0.0, 0.2], waypoints=2)
    # A point 0.11 m above the TCP: inside the palm when the fingers point down, clear when they point up.
    above = PointCloud(torch.tensor([[[0.0, 0.0, 0.31]]]), torch.ones(1, 1, dtype=torch.bool))
    up = down.clone()
    up[..., 3:] = torch.tensor(matrix_to_rot6d(np.diag([1.0, 1.0, 1.0])), dtype=torch.float32)
    assert cost(down, above).item() > 0
    assert cost(up, above).item() == 0


def test_hand_guidance_reaches_the_rotation_of_the_waypoint():
    cost = SphereCollisionCost(0.08, 0.03, positions_in_metres=lambda t: t[..., :3], poses_in_world=_identity,
                               geometry="hand")
    plan = _straight_plan([0.0, 0.0, 0.2], [0.0, 0.0, 0.2], waypoints=2).requires_grad_(True)
    beside = PointCloud(torch.tensor([[[0.0, 0.12, 0.28]]]), torch.ones(1, 1, dtype=torch.bool))
    (gradient,) = torch.autograd.grad(cost(plan, beside).sum(), plan)
    assert gradient[0, 0, 3:].abs().sum() > 0


def _collision_vertices_in_tcp_frame(model, data, geoms) -> np.ndarray:
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    tcp_position, tcp_rotation = data.site_xpos[site], data.site_xmat[site].reshape(3, 3)
    vertices = []
    for geom in geoms:
        assert model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_MESH
        mesh = model.geom_dataid[geom]
        local = model.mesh_vert[model.mesh_vertadr[mesh] : model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]]
        world = data.geom_xpos[geom] + local @ data.geom_xmat[geom].reshape(3, 3).T
        vertices.append((world - tcp_position) @ tcp_rotation)
    return np.concatenate(vertices)


def _farthest_outside(vertices: np.ndarray, spheres) -> float:
    spheres = np.array(spheres)
    return (np.linalg.norm(vertices[:, None] - spheres[None, :, :3], axis=-1) - spheres[None, :, 3]).min(axis=1).max()


def test_every_vertex_of_the_hands_and_link7s_collision_meshes_lies_inside_their_spheres():
    model = load_panda_scene()
    data = mujoco.MjData(model)
    data.qpos[arm_qpos_indices(model)] = HOME_QPOS
    mujoco.mj_forward(model, data)
    hand = _collision_vertices_in_tcp_frame(model, data, hand_geom_ids(model))
    link7 = model.body("robot_link7").id
    wrist = _collision_vertices_in_tcp_frame(
        model, data, [g for g in robot_geom_ids(model) if model.geom_bodyid[g] == link7]
    )
    assert _farthest_outside(hand, HAND_SPHERES) <= 1e-3
    assert _farthest_outside(wrist, LINK7_SPHERES) <= 1e-3


def test_best_of_candidates_keeps_the_lowest_cost_and_breaks_ties_by_path_length():
    through = _straight_plan([0.0, 0.0, 0.2], [1.75, 0.0, 0.2])
    detour = _straight_plan([0.0, 0.3, 0.2], [1.75, 0.3, 0.2])
    detour[0, 1:-1, 1] += 0.05  # clear and longer
    clear = _straight_plan([0.0, 0.3, 0.2], [1.75, 0.3, 0.2])  # clear and the shortest
    deeper = _straight_plan([0.0, 0.0, 0.2], [1.75, 0.0, 0.2])
    deeper[0, :, 1] += 0.09  # through the post's side: less deep than `through`
    cloud = _wall(0.125)
    candidates = torch.stack([torch.cat([through, detour, clear]), torch.cat([deeper, through, deeper])])
    two_clouds = PointCloud(cloud.points.expand(2, -1, -1), cloud.mask.expand(2, -1))
    best = best_of_candidates(candidates, _check(), two_clouds)
    torch.testing.assert_close(best[0], clear[0], rtol=0, atol=0)
    costs = _check().plan_cost(candidates[1], PointCloud(cloud.points.expand(3, -1, -1), cloud.mask.expand(3, -1)))
    torch.testing.assert_close(best[1], candidates[1, costs.argmin()], rtol=0, atol=0)


def _policy(**overrides) -> CapePolicy:
    torch.manual_seed(0)
    return CapePolicy(tiny_config(**overrides), dataset_stats=STATS).eval()


def _normalised(observation: dict) -> dict:
    low, high = STATS[ACTION]["min"], STATS[ACTION]["max"]
    batch = dict(observation)
    for key in (OBS_STATE, OBS_GOAL):
        batch[key] = (observation[key] - low) / (high - low) * 2 - 1
    return batch


def test_escalation_keeps_the_lowest_cost_candidate_of_one_batched_call():
    policy = _policy(collision_geometry="hand", prior_check=True, escalation_candidates=5, guidance_scale=0.0)
    observation = task_in_workspace(STATS, batch=2)
    context, cloud = policy._observe(_normalised(observation), history=None)
    ladder = policy.model.escalation_ladder()
    fresh = EscalationLadder(ladder.check, (policy.config.num_diffusion_steps,), 5)
    # A plan straight through the cloud (it sits between start and goal): the check must fire on it.
    s = torch.linspace(0, 1, policy.config.horizon).view(1, -1, 1)
    straight = context.start.unsqueeze(1) + s * (context.goal - context.start).unsqueeze(1)
    assert fresh.check.fires(straight, cloud).all()
    counter = NetworkPassCounter(policy)
    torch.manual_seed(1)
    with torch.inference_mode():
        chosen, rungs = fresh.climb(straight, policy.model.denoiser(), context, cloud, None, 2, "pad", True)
    assert rungs == 1 and counter.take() == policy.config.num_diffusion_steps  # one batched call
    torch.manual_seed(1)
    with torch.inference_mode():
        candidates = batched_candidates(policy.model.denoiser(), context, cloud, 5,
                                        policy.config.num_diffusion_steps, policy.config.horizon)
    everyone = torch.cat([straight.unsqueeze(1), candidates], dim=1)
    for b in range(2):
        costs = fresh.check.plan_cost(everyone[b], PointCloud(cloud.points[b].expand(6, -1, -1),
                                                              cloud.mask[b].expand(6, -1)))
        assert fresh.check.plan_cost(chosen[b : b + 1], PointCloud(cloud.points[b : b + 1], cloud.mask[b : b + 1])) \
            == costs.min()


def test_best_of_k_first_plan_is_one_batched_call_returning_one_plan_per_environment():
    policy = _policy(plan_candidates=4)
    batch_sizes = []
    policy.model.unet.register_forward_hook(lambda module, inputs, output: batch_sizes.append(inputs[0].shape[0]))
    with torch.inference_mode():
        target = policy.select_action(_normalised(task_in_workspace(STATS, batch=3)))
    assert target.shape == (3, 9)
    assert policy.planned_trajectory().shape == (3, policy.config.horizon, 9)
    assert batch_sizes == [3 * 4] * policy.config.num_diffusion_steps


def test_the_check_and_ladder_time_and_record_every_refinement():
    policy = _policy(collision_geometry="hand", prior_check=True, plan_candidates=2)
    with torch.inference_mode():
        for _ in range(7):
            policy.select_action(_normalised(task_in_workspace(STATS, batch=2)))
    assert len(policy.refinement_rungs) == len(policy.refinement_wall_times) == 3
    assert all(0 <= r <= 2 for r in policy.refinement_rungs)
    assert len(policy.first_plan_rungs) == 1


def _rollout_targets(planner: str, space: str, scale: float) -> list:
    """As the reference was made: 9 steps, each state set to the previous target, fixed seeds."""
    policy = _policy(planner=planner, guidance_space=space, guidance_scale=scale)
    observation = task_in_workspace(STATS, batch=2)
    low, high = STATS[ACTION]["min"], STATS[ACTION]["max"]
    torch.manual_seed(7)
    targets = []
    with torch.inference_mode():
        for _ in range(9):
            target = policy.select_action(_normalised(observation))
            targets.append(target.tolist())
            observation[OBS_STATE] = (target + 1) / 2 * (high - low) + low
    return targets


@pytest.mark.parametrize("planner", ["cape", "mpd_refine", "mpd"])
@pytest.mark.parametrize(("space", "scale"), [("normalized", 0.2), ("metric", 0.05)])
def test_the_papers_planners_reproduce_their_outputs_from_before_the_new_options_exactly(planner, space, scale):
    # The reference was written by the code of commit ebc2134, before the check, the ladder, best-of-K
    # and the hand's spheres existed; with those options off every target must be the same. To the last
    # float32 bits only on the torch build that wrote it: another build's CPU kernels round differently
    # (torch 2.11 differs by up to 1e-6 in a normalised target), while any change of the algorithm moves a
    # target by orders of magnitude more.
    reference = json.loads(REFERENCE.read_text())[f"{planner}-{space}"]
    np.testing.assert_allclose(_rollout_targets(planner, space, scale), reference, rtol=0, atol=1e-5)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("collision_geometry", "gripper", "collision_geometry: expected one of"),
    ("plan_candidates", 0, "plan_candidates: expected an integer >= 1, got 0"),
    ("escalation_candidates", 2.5, "escalation_candidates: expected an integer >= 1, got 2.5"),
    ("prior_check_waypoints", 99, "prior_check_waypoints: expected at most horizon - 1"),
    ("escalation_deltas", (6, 4), "escalation_deltas: expected increasing noise levels"),
    ("escalation_deltas", (99,), "escalation_deltas: expected increasing noise levels"),
])
def test_invalid_prior_check_settings_are_refused_naming_the_field(field, value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        tiny_config(**{field: value})


def test_without_guide_rotation_the_hands_guidance_step_moves_positions_only():
    policy = _policy(collision_geometry="hand", guide_rotation=False, guidance_space="metric")
    cost = policy.model.collision_cost
    denoiser = policy.model.denoiser()
    context, cloud = policy._observe(_normalised(task_in_workspace(STATS, batch=1)), history=None)
    s = torch.linspace(0, 1, policy.config.horizon).view(1, -1, 1)
    tau = context.start.unsqueeze(1) + s * (context.goal - context.start).unsqueeze(1)  # through the cloud
    step = guidance_gradient(tau, cost, cloud) * denoiser.gradient_preconditioner
    assert step[..., :3].abs().sum() > 0 and step[..., 3:].abs().sum() == 0


def test_hand_wrist_sphere_geometry_is_the_hand_and_wrist_spheres_plus_the_papers_sphere_at_the_tcp():
    from lerobot_cape.policy.collision_cost import end_effector_spheres

    offsets, radii = end_effector_spheres("hand_wrist_sphere", 0.08)
    wrist_offsets, wrist_radii = end_effector_spheres("hand_wrist", 0.08)
    torch.testing.assert_close(offsets[:-1], wrist_offsets, rtol=0, atol=0)
    torch.testing.assert_close(radii[:-1], wrist_radii, rtol=0, atol=0)
    torch.testing.assert_close(offsets[-1], torch.zeros(3), rtol=0, atol=0)
    assert radii[-1].item() == pytest.approx(0.08)
