"""Time-indexed guidance (`obstacle_motion`): point velocities from successive clouds, and each waypoint
checked against where the moving points will be when the arm gets there."""

import re

import numpy as np
import pytest
import torch

from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.policy.collision_cost import SphereCollisionCost, nearest_obstacle_distance, waypoint_steps
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.diffusion import PointCloud
from lerobot_cape.policy.motion import ObstacleMotion, PointIdentityMotion, moving_points
from lerobot_cape.policy.planning import repeat_cloud
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import task_in_workspace

PERIOD = 0.1


def _moving_cloud(points, velocities, horizon_s=1.0, mask=None, margin=0.0) -> PointCloud:
    points = torch.as_tensor(points, dtype=torch.float32)
    velocities = torch.as_tensor(velocities, dtype=torch.float32)
    mask = torch.ones(points.shape[:2], dtype=torch.bool) if mask is None else torch.as_tensor(mask)
    moving = mask & velocities.ne(0).any(dim=-1)
    return PointCloud(points, mask, motion=ObstacleMotion(moving, velocities, PERIOD, horizon_s, margin=margin))


def test_point_identity_motion_reads_each_rows_velocity_and_leaves_static_and_padding_rows_still():
    motion = PointIdentityMotion()
    points = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    mask = torch.tensor([[True, True, False]])
    assert not motion.update(points, mask, torch.tensor([0.1])).any()  # the first cloud: nothing known
    moved = points + torch.tensor([[[0.0, 0.0, 0.0], [0.02, -0.01, 0.0], [0.5, 0.0, 0.0]]])
    velocities = motion.update(moved, mask, torch.tensor([0.1]))
    torch.testing.assert_close(velocities, torch.tensor([[[0.0, 0.0, 0.0], [0.2, -0.1, 0.0], [0.0, 0.0, 0.0]]]))
    # The same time again (no period passed): the velocities stay; an unknown time: none.
    torch.testing.assert_close(motion.update(moved, mask, torch.tensor([0.0])), velocities)
    assert not motion.update(moved + 0.01, mask, torch.tensor([float("nan")])).any()
    # Another cloud size (a camera's cloud changing): no row is the same point, so nothing moves.
    assert not motion.update(torch.zeros(1, 4, 3), torch.ones(1, 4, dtype=torch.bool), torch.tensor([0.1])).any()


def test_time_indexed_distance_is_the_distance_to_the_moving_points_where_they_will_be():
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(2, 40, 3, generator=generator)
    velocities = torch.zeros(2, 40, 3)
    velocities[:, :10] = torch.rand(2, 10, 3, generator=generator) - 0.5  # 10 moving points per row
    mask = torch.ones(2, 40, dtype=torch.bool)
    mask[1, 30:] = False
    horizon = 0.7
    cloud = _moving_cloud(points, velocities, horizon, mask)
    centres = torch.rand(2, 24, 3, generator=generator)
    steps = torch.arange(24, dtype=torch.float32) / 2  # two samples per segment, fractional steps round
    got = nearest_obstacle_distance(centres, cloud, steps=steps)
    seconds = (steps.round() * PERIOD).clamp(max=horizon)
    where = points.unsqueeze(1) + velocities.unsqueeze(1) * seconds.view(1, -1, 1, 1)  # (B, M, P, 3)
    distances = torch.linalg.vector_norm(centres.unsqueeze(2) - where, dim=-1).masked_fill(~mask.unsqueeze(1), torch.inf)
    torch.testing.assert_close(got, distances.amin(dim=-1))
    # Without steps (or motion) every point is where it is now, as before.
    static = torch.linalg.vector_norm(centres.unsqueeze(2) - points.unsqueeze(1), dim=-1)
    torch.testing.assert_close(nearest_obstacle_distance(centres, cloud),
                               static.masked_fill(~mask.unsqueeze(1), torch.inf).amin(dim=-1))
    # A repeated cloud (a rung's candidates) answers each row as its original does.
    repeated = repeat_cloud(cloud, 3)
    torch.testing.assert_close(nearest_obstacle_distance(centres.repeat_interleave(3, dim=0), repeated, steps=steps),
                               got.repeat_interleave(3, dim=0))


def test_guidance_pushes_a_waypoint_off_where_an_obstacle_will_be_not_where_it_is():
    cost = SphereCollisionCost(sphere_radius=0.08, safety_margin=0.06, positions_in_metres=lambda tau: tau[..., :3])
    # A point now at x = 0 sliding along +x at 0.2 m/s; the plan passes x = 0.1 at waypoint 5 (0.5 s ahead).
    cloud = _moving_cloud([[[0.0, 0.0, 0.0]]], [[[0.2, 0.0, 0.0]]])
    tau = torch.zeros(1, 8, 9)
    tau[0, :, 0] = torch.linspace(-1.0, 1.0, 8)
    tau[0, :, 1] = 0.5  # far from x = 0 now ...
    tau[0, 5, :2] = torch.tensor([0.1, 0.05])  # ... except waypoint 5, at the point's position 0.5 s from now
    tau.requires_grad_(True)
    value = cost(tau, cloud)
    torch.testing.assert_close(value, torch.tensor([0.14 - 0.05]))
    (gradient,) = torch.autograd.grad(value.sum(), tau)
    assert gradient[0, 5, 1] < 0 and gradient[0, :5].abs().sum() == 0 and gradient[0, 6:].abs().sum() == 0
    # The static cost sees nothing there: the point is 0.11 m from waypoint 5 now.
    static = PointCloud(cloud.points, cloud.mask)
    assert cost(tau, static).item() == pytest.approx(0.14 - float(np.hypot(0.1, 0.05)), abs=1e-6)


def test_a_moving_margin_keeps_the_plan_that_much_further_from_moving_points_only():
    cost = SphereCollisionCost(sphere_radius=0.08, safety_margin=0.06, positions_in_metres=lambda tau: tau[..., :3])
    # Waypoint 5 meets a sliding point 0.05 m away and waypoint 2 a still point 0.12 m away.
    points, velocities = [[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]], [[[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]]]
    tau = torch.zeros(1, 8, 9)
    tau[0, :, 1] = 2.0
    tau[0, 5, :2] = torch.tensor([0.1, 0.05])
    tau[0, 2, :2] = torch.tensor([3.0, 0.12])
    plain = cost(tau, _moving_cloud(points, velocities))
    assert plain.item() == pytest.approx((0.14 - 0.05) + (0.14 - 0.12), abs=1e-6)
    # 0.04 m more for the moving point (reaching 0.18 m), none for the still one.
    wider = cost(tau, _moving_cloud(points, velocities, margin=0.04))
    assert wider.item() == pytest.approx((0.18 - 0.05) + (0.14 - 0.12), abs=1e-6)
    # A waypoint 0.16 m from the moving point is clear without the margin and inside it with it.
    tau[0, 5, :2] = torch.tensor([0.1, 0.16])
    assert cost(tau, _moving_cloud(points, velocities)).item() == pytest.approx(0.02, abs=1e-6)
    assert cost(tau, _moving_cloud(points, velocities, margin=0.04)).item() == pytest.approx(0.02 + 0.02, abs=1e-6)
    # The policy builds the motion with its config's margin.
    config = CapeConfig(obstacle_motion="point_identity", moving_margin=0.04)
    motion = moving_points(config, torch.ones(1, 2, dtype=torch.bool), torch.as_tensor(velocities))
    assert motion.margin == 0.04 and motion.repeated(2).margin == 0.04


def test_waypoint_steps_count_periods_from_waypoint_zero_for_every_sphere():
    torch.testing.assert_close(waypoint_steps(3, 2, 2), torch.tensor([0.0, 0.0, 0.5, 0.5, 1.0, 1.0]))


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("obstacle_motion", "optical_flow", "obstacle_motion: expected one of ('none', 'point_identity', 'point_identity_keep_now', 'observed'), got 'optical_flow'"),
    ("motion_horizon_s", 0.0, "motion_horizon_s: expected a finite number of seconds > 0, got 0.0"),
    ("control_period_s", float("inf"), "control_period_s: expected a finite number of seconds > 0, got inf"),
    ("moving_margin", -0.01, "moving_margin: expected metres in [0, 1), got -0.01"),
    ("moving_margin", 0.02, "moving_margin: expected 0 with obstacle_motion 'none'"),
])
def test_bad_motion_settings_are_refused_by_name(field, value, expected):
    with pytest.raises(ValueError, match=re.escape(expected)):
        CapeConfig(**{field: value})


def test_on_the_crossing_scene_the_full_clouds_rows_give_the_moving_obstacles_velocities():
    env = PandaClutterEnv("crossing", "full", point_cloud_size=1024)
    observation, _ = env.reset(seed=0)
    motion = PointIdentityMotion()
    hold = np.asarray(env.layout.initial_poses[0].tcp_pose)
    def cloud(o):
        return torch.as_tensor(o["point_cloud"])[None], torch.as_tensor(o["point_cloud_mask"] > 0.5)[None]
    motion.update(*cloud(observation), torch.tensor([PERIOD]))
    for _ in range(3):
        observation, *_ = env.step(hold)
        velocities = motion.update(*cloud(observation), torch.tensor([PERIOD]))[0].numpy()
    t = env.data.time
    speeds = np.linalg.norm(velocities, axis=1)
    expected = [np.linalg.norm(m.position(t) - m.position(t - PERIOD)) / PERIOD for m in env.layout.moving]
    moving = speeds > 0
    assert 0 < moving.sum() < len(speeds)
    # Every moving row moves as one of the obstacles does (over the last period), every static row not at all.
    assert np.all(np.min(np.abs(speeds[moving, None] - np.asarray(expected)[None]), axis=1) < 1e-4)
    env.close()


def _slid(observation: dict, metres: float, rows: int = 8) -> dict:
    """The observation with the cloud's first `rows` points `metres` further along y."""
    slid = dict(observation)
    slid["observation.point_cloud"] = observation["observation.point_cloud"].clone()
    slid["observation.point_cloud"][:, :rows, 1] += metres
    return slid


def test_the_policy_reads_velocities_per_control_period_in_select_action_and_per_call_in_rtc_chunks(
        make_policy, tiny_dataset_stats):
    seen = []
    policy = make_policy(obstacle_motion="point_identity")
    original = policy._planner.next_target
    policy._planner.next_target = lambda context, cloud: (seen.append(cloud.motion), original(context, cloud))[1]
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = task_in_workspace(tiny_dataset_stats)
    with torch.inference_mode():
        policy.select_action(preprocessor(dict(observation)))
        policy.select_action(preprocessor(_slid(observation, 0.01)))
    assert seen[0] is None  # the first cloud: nothing known yet
    torch.testing.assert_close(seen[1].velocities[0, :8], torch.tensor([[0.0, 0.1, 0.0]]).expand(8, 3))
    assert seen[1].moving[0].sum() == 8
    # Under RTC a call that comes k periods after the last one (k - 1 executed states between) divides by k.
    policy.reset()
    original_chunk = policy._planner.next_chunk
    policy._planner.next_chunk = lambda context, cloud, *a: (seen.append(cloud.motion), original_chunk(context, cloud, *a))[1]
    with torch.inference_mode():
        normalised = preprocessor(dict(observation))
        policy.predict_action_chunk(normalised, inference_delay=0)
        later = preprocessor(_slid(observation, 0.03))
        policy.predict_action_chunk(later, inference_delay=0, executed_states=later["observation.state"][:, None].expand(1, 2, 9))
    torch.testing.assert_close(seen[-1].velocities[0, :8], torch.tensor([[0.0, 0.1, 0.0]]).expand(8, 3))
    # Off (the paper's cost), no motion is read at all.
    static = make_policy()
    static._planner.next_target = lambda context, cloud: (seen.append(cloud.motion), original(context, cloud))[1]
    with torch.inference_mode():
        static.select_action(preprocessor(dict(observation)))
        static.select_action(preprocessor(_slid(observation, 0.01)))
    assert seen[-1] is None


def test_with_observed_motion_the_policy_takes_the_camera_pipelines_velocities_and_refuses_a_batch_without(
        make_policy, tiny_dataset_stats):
    seen = []
    policy = make_policy(obstacle_motion="observed", moving_margin=0.02)
    original = policy._planner.next_target
    policy._planner.next_target = lambda context, cloud: (seen.append(cloud.motion), original(context, cloud))[1]
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    observation = task_in_workspace(tiny_dataset_stats)
    observation["observation.point_cloud_mask"][:, -4:] = 0.0  # padding rows
    velocities = torch.zeros_like(observation["observation.point_cloud"])
    velocities[:, :8, 1] = 0.2
    velocities[:, -4:, 0] = 5.0  # on padding: ignored
    with torch.inference_mode():
        policy.select_action(preprocessor({**observation, "observation.point_cloud_velocity": velocities}))
    # From the first call on (nothing to wait for): the rows the pipeline saw moving, padding left out.
    assert seen[0].moving[0].sum() == 8 and seen[0].margin == 0.02
    torch.testing.assert_close(seen[0].velocities[0, :8], torch.tensor([[0.0, 0.2, 0.0]]).expand(8, 3))
    assert not seen[0].velocities[0, 8:].any()
    key = "observation.point_cloud_velocity"
    for bad, expected in (
        ({}, f"{key}: expected a tensor of shape (1, 256, 3) with obstacle_motion 'observed'"),
        ({key: velocities[:, :10]}, f"{key}: expected a tensor of shape (1, 256, 3), got (1, 10, 3)"),
        ({key: torch.full_like(velocities, float("nan"))}, f"{key}: expected finite values (m/s), got NaN or inf"),
    ):
        with pytest.raises(ValueError, match=re.escape(expected)), torch.inference_mode():
            policy.select_action(preprocessor({**observation, **bad}))
