"""The Gymnasium environment: episodes, outcomes, IK tracking, bad input, metrics, rendering, registration."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lerobot_cape.envs  # noqa: F401  (registers the gym ids)
from lerobot_cape.envs import gym_id
from lerobot_cape.envs.metrics import (
    RecordEpisodeMetrics,
    outcome_rates,
    path_length,
    read_metrics,
    turning_angle,
)
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
from lerobot_cape.envs.scenes import REGIMES, SCENE_NAMES
from lerobot_cape.rotations import rotation_angle_between


def _straight_line_to_goal(env, observation, spacing=0.025, max_steps=80):
    """Steps the TCP along the straight segment to the goal, keeping the goal orientation."""
    goal = observation["goal"].astype(np.float64)
    for _ in range(max_steps):
        position = observation["agent_pos"][:3].astype(np.float64)
        offset = goal[:3] - position
        action = goal.copy()
        action[:3] = position + offset * min(1.0, spacing / max(np.linalg.norm(offset), 1e-9))
        observation, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return info, reward, terminated
    return info, reward, terminated


def test_all_eight_gym_ids_are_registered_on_import():
    for scene in SCENE_NAMES:
        for regime in REGIMES:
            assert gym_id(scene, regime) in gym.registry
    assert gym_id("medium", "wrist") == "lerobot_cape/PandaClutter-Medium-Wrist-v0"


@pytest.mark.parametrize("regime", REGIMES)
def test_env_passes_the_gymnasium_env_checker(regime):
    env = gym.make(gym_id("concept", regime), render_mode="rgb_array")
    check_env(env.unwrapped)
    env.close()


def test_observation_has_the_contract_keys_shapes_and_the_goal_of_the_layout():
    env = PandaClutterEnv("easy", "full", point_cloud_size=512)
    observation, info = env.reset(seed=7)
    assert observation["agent_pos"].shape == (9,) and observation["goal"].shape == (9,)
    assert observation["point_cloud"].shape == (512, 3) and observation["point_cloud_mask"].shape == (512,)
    assert observation["point_cloud_mask"].sum() == 512  # the full cloud always fills P
    assert (info["layout"], info["initial_pose"]) == (1, 2)
    assert np.allclose(observation["goal"], env.layout.goal_pose, atol=1e-6)
    assert np.allclose(observation["agent_pos"], env.layout.initial_poses[2].tcp_pose, atol=1e-4)
    assert np.allclose(observation["joint_positions"], env.layout.initial_poses[2].qpos, atol=1e-6)
    assert info["outcome"] == "running" and not info["collision"] and info["min_clearance"] > 0
    assert observation in env.observation_space
    again, _ = env.reset(seed=7)
    assert all(np.array_equal(observation[k], again[k]) for k in observation)
    env.close()


def test_straight_motion_into_the_concept_wall_is_a_collision_and_ends_the_episode(tmp_path):
    env = RecordEpisodeMetrics(PandaClutterEnv("concept", "full"), tmp_path / "m.jsonl")
    observation, _ = env.reset(seed=0)
    info, reward, terminated = _straight_line_to_goal(env, observation)
    assert terminated and reward == 0.0
    assert info["collision"] and info["outcome"] == "collision" and not info["is_success"]
    assert info["min_clearance"] <= 0.0
    (record,) = read_metrics(tmp_path / "m.jsonl")
    assert record["outcome"] == "collision" and record["hand_collision"] == info["hand_collision"]
    # The record names what the straight line met: some of Env1's pyramid, all static.
    touched = info["collision_obstacles"]
    assert touched == record["collision_obstacles"] and touched and max(touched) < len(env.unwrapped.layout.obstacles)
    assert not info["moving_collision"] and not record["moving_collision"]
    env.close()


def test_planned_collision_free_motion_reaches_the_goal_without_collision(tmp_path, planned_tcp_waypoints):
    env = RecordEpisodeMetrics(PandaClutterEnv("easy", "full"), tmp_path / "m.jsonl")
    env.reset(seed=0)
    layout = env.unwrapped.layout
    for waypoint in list(planned_tcp_waypoints(layout, 0)) + [np.asarray(layout.goal_pose)] * 10:
        observation, reward, terminated, truncated, info = env.step(waypoint)
        if terminated or truncated:
            break
    assert terminated and info["is_success"] and reward == 1.0
    assert not info["collision"] and not info["hand_collision"] and info["min_clearance"] > 0
    (record,) = read_metrics(tmp_path / "m.jsonl")
    assert record["outcome"] == "success" and record["path_length"] > 0.3
    assert record["ik_unreachable_steps"] == 0
    # The record measures the executed TCP path it keeps, and the last step's info carries it.
    assert len(env.tcp_path) == record["steps"] + 1 and info["episode_metrics"] == record
    assert record["path_length"] == path_length(env.tcp_path)
    assert record["turning_angle"] == turning_angle(env.tcp_path)
    env.close()


def test_ik_tracks_a_reachable_target_within_2_mm_and_0_01_rad_after_one_second():
    env = PandaClutterEnv("concept", "full")
    observation, _ = env.reset(seed=3)
    target = observation["agent_pos"].astype(np.float64)
    target[:3] += [0.03, -0.02, 0.03]
    for _ in range(10):
        observation, _, _, _, info = env.step(target)
        assert not info["ik_unreachable"]
    assert np.linalg.norm(observation["agent_pos"][:3] - target[:3]) < 2e-3
    assert rotation_angle_between(observation["agent_pos"].astype(np.float64)[3:], target[3:]) < 0.01
    env.close()


def test_unreachable_target_is_tracked_best_effort_and_counted(tmp_path):
    env = RecordEpisodeMetrics(PandaClutterEnv("concept", "full", max_episode_steps=4), tmp_path / "m.jsonl")
    observation, _ = env.reset(seed=0)
    target = observation["agent_pos"].astype(np.float64)
    target[:3] = [2.5, 0.0, 0.4]  # beyond the arm's reach
    for _ in range(4):
        observation, _, terminated, truncated, info = env.step(target)
        assert info["ik_unreachable"]
        assert np.all(np.isfinite(observation["agent_pos"]))
    assert truncated and info["outcome"] == "not_completed"
    (record,) = read_metrics(tmp_path / "m.jsonl")
    assert record["ik_unreachable_steps"] == 4 and record["steps"] == 4
    env.close()


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.full(9, np.nan), "finite"),
        (np.r_[0.5, 0.0, np.inf, 1, 0, 0, 0, 1, 0], "finite"),
        (np.zeros(7), "shape"),
        (np.zeros((2, 9)), "shape"),
        (np.r_[0.5, 0.0, 0.2, 1, 0, 0, 2, 0, 0], "non-parallel"),
    ],
)
def test_bad_actions_raise_value_errors_naming_the_action(bad, message):
    env = PandaClutterEnv("concept", "full")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"action.*{message}"):
        env.step(bad)
    env.close()


def test_metrics_file_gets_one_line_per_episode_with_every_field_and_rates_sum_to_one(tmp_path):
    path = tmp_path / "metrics.jsonl"
    env = RecordEpisodeMetrics(PandaClutterEnv("concept", "full", max_episode_steps=2), path)
    for seed in (0, 1):
        observation, _ = env.reset(seed=seed)
        for _ in range(2):
            env.step(observation["agent_pos"])
    env.reset(seed=2)
    env.step(observation["agent_pos"])
    env.close()  # an episode cut short by close() is recorded as not completed
    records = read_metrics(path)
    assert [r["seed"] for r in records] == [0, 1, 2]
    assert set(records[0]) == {
        "scene", "regime", "layout", "initial_pose", "seed", "outcome", "steps", "path_length",
        "turning_angle", "mean_squared_jerk", "min_clearance", "hand_collision", "ik_unreachable_steps",
        "torque_limited_steps", "velocity_limited_steps", "acceleration_limited_steps", "collision_obstacles",
        "moving_collision",
    }
    assert [r["steps"] for r in records] == [2, 2, 1]
    assert all(r["outcome"] == "not_completed" for r in records)
    rates = outcome_rates(records + [{"outcome": "success"}, {"outcome": "collision"}])
    assert sum(rates.values()) == pytest.approx(1.0) and rates["SR"] == pytest.approx(0.2)


def test_render_gives_an_rgb_uint8_frame_and_render_fps_is_10():
    env = PandaClutterEnv("medium", "full", render_mode="rgb_array", render_height=120, render_width=160)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8 and frame.std() > 10
    assert env.metadata["render_fps"] == 10
    env.close()
