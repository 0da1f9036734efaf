"""`moving_m` / `moving_delta`: CAPE's schedule while the cloud shows moving points, the paper's m and delta
otherwise, in `select_action`, under real-time chunking, and in the real-time executor's call schedule."""

import pytest
import torch

from lerobot_cape.evaluation.realtime import replan_interval
from lerobot_cape.policy import work
from lerobot_cape.policy.configuration_cape import CapeConfig
from lerobot_cape.policy.processor_cape import make_cape_pre_post_processors

from .helpers import task_in_workspace

MOVING_SCHEDULE = {"obstacle_motion": "point_identity", "m": 2, "delta": 2, "moving_m": 1, "moving_delta": 4}


def _slid(observation: dict, metres: float, rows: int = 8) -> dict:
    """The observation with the cloud's first `rows` points `metres` further along y."""
    slid = dict(observation)
    slid["observation.point_cloud"] = observation["observation.point_cloud"].clone()
    slid["observation.point_cloud"][:, :rows, 1] += metres
    return slid


def _calls(policy, observations, preprocessor) -> list[tuple[bool, int]]:
    """Per select_action call: whether it planned, and the network passes it made."""
    calls = []
    with torch.inference_mode():
        for observation in observations:
            plans, before = len(policy.refinement_wall_times) + len(policy.first_plan_wall_times), work.snapshot()
            policy.select_action(preprocessor(observation))
            planned = len(policy.refinement_wall_times) + len(policy.first_plan_wall_times) > plans
            calls.append((planned, work.since(before).get("network_calls", 0)))
    return calls


def test_cape_replans_every_waypoint_from_more_noise_while_points_move_and_every_m_otherwise(
        make_policy, tiny_dataset_stats):
    policy = make_policy(**MOVING_SCHEDULE)
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    still = task_in_workspace(tiny_dataset_stats)
    # Three still clouds, three of a sliding obstacle, then still again.
    observations = [still] * 3 + [_slid(still, 0.01 * k) for k in (1, 2, 3)] + [_slid(still, 0.03)] * 4
    calls = _calls(policy, observations, preprocessor)
    T = policy.config.num_diffusion_steps
    assert calls[0] == (True, T)  # the first plan, from noise
    assert calls[1] == (False, 0)  # still: waypoint 2 of the prefix m = 2
    assert calls[2] == (True, 2)  # the still schedule's refinement, delta 2
    assert calls[3:6] == [(True, 4)] * 3  # moving: every waypoint, delta 4
    # Still again (no displacement since the last cloud): m 2, delta 2.
    assert [planned for planned, _ in calls[6:]] == [False, True, False, True]
    assert [passes for planned, passes in calls[6:] if planned] == [2, 2]


def test_with_a_still_cloud_the_moving_schedule_plans_bit_for_bit_as_the_paper_schedule(
        make_policy, tiny_dataset_stats):
    actions = {}
    for name, settings in {"paper": {"obstacle_motion": "point_identity"}, "moving": MOVING_SCHEDULE}.items():
        policy = make_policy(**settings)
        preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
        observation = preprocessor(task_in_workspace(tiny_dataset_stats))
        torch.manual_seed(5)
        with torch.inference_mode():
            actions[name] = torch.stack([policy.select_action(dict(observation)) for _ in range(7)])
    assert torch.equal(actions["paper"], actions["moving"])


def test_under_rtc_the_call_period_and_noise_level_follow_the_cloud(make_policy, tiny_dataset_stats):
    policy = make_policy(**MOVING_SCHEDULE)
    preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
    still = task_in_workspace(tiny_dataset_stats)
    assert replan_interval(policy) == 2  # before any call: m
    passes = []
    with torch.inference_mode():
        for observation in (still, _slid(still, 0.01), _slid(still, 0.01)):
            before = work.snapshot()
            policy.predict_action_chunk(preprocessor(observation), inference_delay=1)
            passes.append((work.since(before).get("network_calls", 0), replan_interval(policy)))
    T = policy.config.num_diffusion_steps
    assert passes == [(T, 2), (4, 1), (2, 2)]


def test_without_moving_escalation_the_ladder_stays_off_while_points_move_and_climbs_otherwise(
        make_policy, tiny_dataset_stats):
    # A check that fires on every plan (any point within 0.9 m of the hand), so the ladder climbs whenever
    # it runs: one rung, a fresh plan of escalation_candidates from noise.
    firing = {**MOVING_SCHEDULE, "prior_check": True, "prior_check_margin": 0.9, "escalation_deltas": (),
              "escalation_candidates": 1}
    still = task_in_workspace(tiny_dataset_stats)
    observations = [still] * 3 + [_slid(still, 0.01 * k) for k in (1, 2)] + [_slid(still, 0.02)] * 3
    passes, rungs = {}, {}
    for escalation in (True, False):
        policy = make_policy(**firing, moving_escalation=escalation)
        preprocessor, _ = make_cape_pre_post_processors(policy.config, dataset_stats=tiny_dataset_stats)
        passes[escalation] = [n for planned, n in _calls(policy, observations, preprocessor) if planned]
        rungs[escalation] = list(policy.refinement_rungs)
    T = policy.config.num_diffusion_steps
    # Refinements: still (delta 2), two while points move (delta 4), still again (delta 2).
    assert passes[True] == [2 * T, 2 + T, 4 + T, 4 + T, 2 + T]
    assert rungs[True] == [1, 1, 1, 1]
    assert passes[False] == [2 * T, 2 + T, 4, 4, 2 + T]
    assert rungs[False] == [1, 0, 0, 1]


@pytest.mark.parametrize(("settings", "expected"), [
    ({"moving_m": 1}, "moving_m: expected null with obstacle_motion 'none'"),
    ({"moving_escalation": False}, "moving_escalation: expected true with obstacle_motion 'none'"),
    ({"obstacle_motion": "point_identity", "moving_escalation": "no"},
     "moving_escalation: expected true or false, got 'no'"),
    ({"obstacle_motion": "point_identity", "moving_m": 0}, r"moving_m: expected null or an integer in 1\.\.30, got 0"),
    ({"obstacle_motion": "point_identity", "moving_delta": 26},
     r"moving_delta: expected null or an integer in 1\.\.25, got 26"),
    ({"obstacle_motion": "point_identity", "moving_delta": True}, "moving_delta: expected null or an integer"),
])
def test_bad_moving_schedules_are_refused_by_name(settings, expected):
    with pytest.raises(ValueError, match=expected):
        CapeConfig(**settings)
