"""Full-body guidance (`arm_links`): the arm's links in the cost and the check, placed from the joint angles."""

import numpy as np
import pytest
import torch

from lerobot_cape.constants import OBS_JOINTS
from lerobot_cape.policy.collision_cost import SphereCollisionCost
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.diffusion import PointCloud, guidance_gradient
from lerobot_cape.policy.planning import PriorQualityCheck
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors
from lerobot_cape.robot.arm_path import ArmPathPredictor
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS

from .helpers import task_in_workspace

JOINTS = torch.tensor(HOME_QPOS, dtype=torch.float32).unsqueeze(0)


def _identity(tau):
    return tau


def _cost(arm_links: bool) -> SphereCollisionCost:
    return SphereCollisionCost(0.08, 0.03, positions_in_metres=lambda t: t[..., :3], poses_in_world=_identity,
                               geometry="hand_wrist", arm_links=arm_links)


def _plan(waypoints: int = 12) -> torch.Tensor:
    """From the home pose, 0.3 m along +y in a straight line."""
    start = PandaKinematics().fk(HOME_QPOS)
    goal = start.copy()
    goal[1] += 0.3
    return torch.tensor(np.linspace(start, goal, waypoints), dtype=torch.float32).unsqueeze(0)


def _post_at_the_forearm(plan: torch.Tensor, waypoint: int) -> PointCloud:
    """A short row of points 5 cm beside the forearm's (link 5) sphere centre where the tracker will have it
    at `waypoint` (inside the sphere, off its centre, where the distance has no gradient)."""
    predictor = ArmPathPredictor()
    path = predictor.predict(HOME_QPOS, plan[0].double().numpy())
    forearm = [s for s, b in enumerate(predictor.sphere_bodies) if b == predictor.model.body("robot_link5").id]
    centre = torch.tensor(path.centres[waypoint, forearm[1]], dtype=torch.float32) + torch.tensor([0.0, 0.0, 0.05])
    points = centre + torch.linspace(-0.02, 0.02, 9).unsqueeze(1) * torch.tensor([[1.0, 0.0, 0.0]])
    return PointCloud(points.unsqueeze(0), torch.ones(1, 9, dtype=torch.bool), arm_joints=JOINTS)


def test_a_cloud_at_the_forearm_costs_only_with_the_links_and_guidance_moves_the_plan_off_it():
    plan = _plan()
    cloud = _post_at_the_forearm(plan, waypoint=6)
    assert _cost(arm_links=False)(plan, cloud).item() == 0.0  # the hand and wrist are far from it
    cost = _cost(arm_links=True)
    before = cost(plan, cloud).item()
    assert before > 0.0
    gradient = guidance_gradient(plan, cost, cloud)
    assert gradient[0, 6, :3].norm() > 0
    # A small step against the gradient (positions only) lowers the links' overlap.
    step = torch.zeros_like(plan)
    step[..., :3] = gradient[..., :3]
    assert cost(plan - 0.02 * step / step.norm(), cloud).item() < before


def test_the_check_fires_on_a_link_collision_in_its_prefix_and_not_beyond_it():
    plan = _plan()
    near = _post_at_the_forearm(plan, waypoint=2)
    far = _post_at_the_forearm(plan, waypoint=10)
    check = PriorQualityCheck(_cost(arm_links=True), _identity, waypoints=4, points_per_segment=4, margin=0.0)
    hand_only = PriorQualityCheck(_cost(arm_links=False), _identity, waypoints=4, points_per_segment=4, margin=0.0)
    assert check.fires(plan, near).item()
    assert not hand_only.fires(plan, near).item()
    assert not check.fires(plan, far).item()
    assert check.plan_cost(plan, far).item() > 0.0  # the ranking still sees it


def test_a_policy_with_arm_links_needs_the_joint_angles_and_plans_with_them(make_policy, tiny_dataset_stats):
    policy = make_policy(arm_links=True, guidance_space="metric", guidance_scale=0.05)
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = task_in_workspace(tiny_dataset_stats, batch=2)
    with torch.inference_mode(), pytest.raises(ValueError, match=rf"{OBS_JOINTS}: expected a tensor of shape"):
        policy.select_action(preprocessor(dict(observation)))
    policy.reset()
    with torch.inference_mode(), pytest.raises(ValueError, match=rf"{OBS_JOINTS}: expected shape \(2, 7\)"):
        policy.select_action(preprocessor({**observation, OBS_JOINTS: torch.zeros(2, 6)}))
    policy.reset()
    joints = np.tile(HOME_QPOS.astype(np.float32), (2, 1))  # numpy, as a user's own loop passes it
    with torch.inference_mode():
        action = policy.select_action(preprocessor({**observation, OBS_JOINTS: joints}))
    assert action.shape == (2, 9) and torch.isfinite(action).all()


def test_arm_links_must_be_a_boolean():
    with pytest.raises(ValueError, match="arm_links: expected true or false"):
        CapeConfig(device="cpu", arm_links="yes")
