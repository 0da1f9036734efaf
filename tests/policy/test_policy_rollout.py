"""select_action runs Algorithm 2 (or a baseline) over a rollout, through LeRobot's real processors."""

import pytest
import torch

from lerobot_cape.constants import OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.policy.diffusion import PointCloud
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import NetworkPassCounter, rollout, stats_of, task_in_workspace


def test_select_action_returns_finite_targets_and_the_plan_is_clamped_to_start_and_goal(make_policy, tiny_dataset_stats):
    policy = make_policy()
    observation = task_in_workspace(tiny_dataset_stats, batch=3)
    actions = rollout(policy, observation, steps=1)
    assert actions[0].shape == (3, 9) and torch.isfinite(actions[0]).all()
    plan = policy.planned_trajectory()
    assert plan.shape == (3, policy.config.horizon, 9)
    torch.testing.assert_close(plan[:, 0], observation[OBS_STATE], atol=1e-5, rtol=0)
    torch.testing.assert_close(plan[:, -1], observation[OBS_GOAL], atol=1e-5, rtol=0)
    torch.testing.assert_close(actions[0], plan[:, 1], atol=1e-5, rtol=0)


def test_first_plan_takes_T_network_passes_and_each_cape_refinement_delta(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape", delta=3, m=2)
    counter = NetworkPassCounter(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    rollout(policy, observation, steps=1)
    assert counter.take() == policy.config.num_diffusion_steps
    rollout(policy, observation, steps=1)  # second waypoint of the prefix: no planning
    assert counter.take() == 0
    rollout(policy, observation, steps=1)
    assert counter.take() == 3
    assert len(policy.first_plan_wall_times) == 1 and len(policy.refinement_wall_times) == 1


def test_cape_refinement_starts_from_the_current_state(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    observation = task_in_workspace(tiny_dataset_stats)
    rollout(policy, observation, steps=policy.config.m)
    moved = dict(observation)
    moved[OBS_STATE] = observation[OBS_STATE] + torch.tensor([0.01, 0.0, 0.0] + [0.0] * 6)
    rollout(policy, moved, steps=1)
    torch.testing.assert_close(policy.planned_trajectory()[:, 0], moved[OBS_STATE], atol=1e-5, rtol=0)
    torch.testing.assert_close(policy.planned_trajectory()[:, -1], moved[OBS_GOAL], atol=1e-5, rtol=0)


def test_mpd_plans_once_and_then_holds_the_goal(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="mpd")
    counter = NetworkPassCounter(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    actions = rollout(policy, observation, steps=policy.config.horizon + 3)
    assert counter.take() == policy.config.num_diffusion_steps
    assert policy.refinement_wall_times == []
    for action in actions[policy.config.horizon - 2 :]:
        torch.testing.assert_close(action, observation[OBS_GOAL], atol=1e-5, rtol=0)


def test_mpd_refine_replans_from_noise_with_T_passes_every_m_waypoints(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="mpd_refine", m=3)
    counter = NetworkPassCounter(policy)
    rollout(policy, task_in_workspace(tiny_dataset_stats), steps=3 * 3)
    assert counter.take() == 3 * policy.config.num_diffusion_steps
    assert len(policy.refinement_wall_times) == 2


def test_dp_guidance_clamps_the_start_but_not_the_goal(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="dp_guidance")
    counter = NetworkPassCounter(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    rollout(policy, observation, steps=policy.config.m + 1)
    assert counter.take() == 2 * policy.config.num_diffusion_steps
    plan = policy.planned_trajectory()
    torch.testing.assert_close(plan[:, 0], observation[OBS_STATE], atol=1e-5, rtol=0)
    assert (plan[:, -1] - observation[OBS_GOAL]).abs().max() > 1e-3


def test_reset_forgets_the_prior_so_the_next_call_plans_from_noise(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    counter = NetworkPassCounter(policy)
    observation = task_in_workspace(tiny_dataset_stats)
    rollout(policy, observation, steps=1)
    policy.reset()
    assert policy.planned_trajectory() is None
    rollout(policy, observation, steps=1)
    assert counter.take() == 2 * policy.config.num_diffusion_steps
    assert len(policy.first_plan_wall_times) == 2


def test_planner_can_be_switched_on_the_same_network_at_reset(make_policy, tiny_dataset_stats):
    policy = make_policy(planner="cape")
    policy.config.planner = "mpd"
    policy.reset()
    counter = NetworkPassCounter(policy)
    rollout(policy, task_in_workspace(tiny_dataset_stats), steps=policy.config.m + 2)
    assert counter.take() == policy.config.num_diffusion_steps


def _plan_cost(policy, observation, seed: int) -> torch.Tensor:
    torch.manual_seed(seed)
    policy.reset()
    rollout(policy, observation, steps=1)
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=stats_of(policy))
    batch = preprocessor(dict(observation))
    cloud = PointCloud(batch[OBS_POINT_CLOUD], batch[OBS_POINT_CLOUD_MASK].bool())
    return policy.model.collision_cost(policy._planner.tau_0, cloud)


def test_guidance_lowers_the_collision_cost_of_a_plan_through_an_obstacle(make_policy, tiny_dataset_stats):
    observation = task_in_workspace(tiny_dataset_stats, batch=8, points=512)
    unguided = _plan_cost(make_policy(guidance_scale=0.0), observation, seed=1)
    guided = _plan_cost(make_policy(guidance_scale=0.2), observation, seed=1)
    assert unguided.mean() > 0
    print(f"collision cost of the plans: lambda=0 {unguided.mean():.4f} m, lambda=0.2 {guided.mean():.4f} m")
    assert guided.mean() < 0.9 * unguided.mean()


def test_an_empty_cloud_gives_the_unguided_plan(make_policy, tiny_dataset_stats):
    observation = task_in_workspace(tiny_dataset_stats, batch=2, obstacle=False)
    policy = make_policy(guidance_scale=0.0)
    torch.manual_seed(5)
    rollout(policy, observation, steps=1)
    unguided = policy.planned_trajectory()
    policy = make_policy(guidance_scale=0.2)
    torch.manual_seed(5)
    rollout(policy, observation, steps=1)
    torch.testing.assert_close(policy.planned_trajectory(), unguided)


def test_missing_mask_means_every_point_is_real(make_policy, tiny_dataset_stats):
    observation = task_in_workspace(tiny_dataset_stats, batch=2)
    without_mask = {k: v for k, v in observation.items() if k != OBS_POINT_CLOUD_MASK}
    policy = make_policy()
    torch.manual_seed(2)
    with_mask_action = rollout(policy, observation, steps=1)[0]
    policy = make_policy()
    torch.manual_seed(2)
    torch.testing.assert_close(rollout(policy, without_mask, steps=1)[0], with_mask_action)


def test_predict_action_chunk_returns_the_plan_after_the_current_state_and_keeps_it(make_policy, tiny_dataset_stats):
    policy = make_policy()
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=stats_of(policy))
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(preprocessor(task_in_workspace(tiny_dataset_stats, batch=2)))
    assert chunk.shape == (2, policy.config.horizon - 1, 9)
    # The RTC contract (tests/policy/test_rtc.py): the chunk is the current plan's waypoints 1..N-1.
    torch.testing.assert_close(policy.planned_trajectory()[:, 1:], policy.model.unnormalize(chunk))


def test_a_different_batch_size_mid_rollout_asks_for_reset(make_policy, tiny_dataset_stats):
    policy = make_policy()
    rollout(policy, task_in_workspace(tiny_dataset_stats, batch=2), steps=1)
    with pytest.raises(ValueError, match="reset"):
        rollout(policy, task_in_workspace(tiny_dataset_stats, batch=3), steps=1)
