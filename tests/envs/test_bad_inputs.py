"""Bad settings and API misuse of the env raise an error naming the field, the expected form and what came."""

import gymnasium as gym
import numpy as np
import pytest

import lerobot_cape.envs  # noqa: F401  (registers the gym ids)
from lerobot_cape.envs import gym_id
from lerobot_cape.envs.configs import PandaClutterEnvConfig
from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("voxel_size", 0.0),
        ("voxel_size", -0.01),
        ("wrist_max_depth", 0.0),
        ("wrist_max_depth", -1.5),
        ("max_episode_steps", 2.5),
        ("max_episode_steps", "200"),
        ("max_episode_steps", 0),
        ("point_cloud_size", 100.7),
        ("point_cloud_size", "many"),
        ("point_cloud_size", -1),
        ("goal_position_tolerance", -0.03),
        ("goal_position_tolerance", float("nan")),
        ("goal_orientation_tolerance", -0.1),
        ("goal_orientation_tolerance", float("nan")),
    ],
)
def test_a_bad_constructor_setting_names_the_field_and_the_value(field, value):
    with pytest.raises(ValueError, match=rf"{field}: expected .*, got {value!r}"[:-1]):
        PandaClutterEnv("concept", "wrist", **{field: value})


@pytest.mark.parametrize("size", [(0, 96), (96, -4), (96,), 96])
def test_a_wrist_camera_without_two_positive_sides_is_refused(size):
    with pytest.raises(ValueError, match=r"wrist_camera_size: expected \(height, width\), two positive ints"):
        PandaClutterEnv("concept", "wrist", wrist_camera_size=size)


@pytest.mark.parametrize(("field", "value"), [("point_cloud_size", "2048"), ("max_episode_steps", 1.5)])
def test_the_lerobot_env_config_refuses_a_non_integer_size(field, value):
    with pytest.raises(ValueError, match=f"{field}: expected a positive int, got {value!r}"):
        PandaClutterEnvConfig(**{field: value})


def test_an_unsupported_render_mode_raises_gymnasiums_unsupported_mode():
    with pytest.raises(gym.error.UnsupportedMode, match="render_mode: expected None or 'rgb_array', got 'human'"):
        PandaClutterEnv("concept", "full", render_mode="human")


def test_render_without_a_render_mode_raises_unsupported_mode():
    env = PandaClutterEnv("concept", "full", point_cloud_size=16)
    env.reset(seed=0)
    with pytest.raises(gym.error.UnsupportedMode, match="render_mode: expected 'rgb_array' for render"):
        env.render()
    env.close()


def test_step_before_reset_raises_gymnasiums_reset_needed_bare_and_through_gym_make():
    with pytest.raises(gym.error.ResetNeeded, match="step: expected a reset"):
        PandaClutterEnv("concept", "full", point_cloud_size=16).step(np.zeros(9))
    env = gym.make(gym_id("concept", "full"), point_cloud_size=16)
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(9))
    env.close()


@pytest.mark.parametrize("position", [[1e30, 0.0, 0.5], [-1e30, 1e30, -1e30]])
def test_an_absurdly_far_target_is_tracked_best_effort_and_flagged(position):
    env = PandaClutterEnv("concept", "full", point_cloud_size=16, max_episode_steps=2)
    observation, _ = env.reset(seed=0)
    target = observation["agent_pos"].astype(np.float64)
    target[:3] = position
    for _ in range(2):
        observation, _, _, truncated, info = env.step(target)
        assert info["ik_unreachable"]
        assert np.all(np.isfinite(observation["agent_pos"]))
    assert truncated and info["outcome"] in ("not_completed", "collision")
    env.close()
