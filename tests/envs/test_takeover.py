"""A plan taking over part-way through a control period (`PandaClutterEnv.take_over_at`), and holding still."""

import gymnasium as gym
import numpy as np
import pytest

from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv

SEED = 3


def _offset(pose, dx):
    target = np.asarray(pose, dtype=np.float64).copy()
    target[:3] += dx
    return target


@pytest.fixture(scope="module")
def env():
    environment = PandaClutterEnv("medium", "full", point_cloud_size=256)
    yield environment
    environment.close()


def _targets(env):
    observation, _ = env.reset(seed=SEED)
    start = observation["agent_pos"]
    return _offset(start, [0.03, 0.02, 0.0]), _offset(start, [0.0, -0.03, 0.02])


def _state(env):
    return env.data.qpos.copy(), env.data.qvel.copy()


def test_a_takeover_at_the_periods_first_or_last_physics_step_is_a_plain_step(env):
    a, b = _targets(env)
    env.step(a)
    env.step(b)
    plain = _state(env)

    a, b = _targets(env)
    env.take_over_at(0, b)  # a takes over at once: b never acts
    env.step(a)
    env.take_over_at(50, b)  # b acts all period: the action a never does
    _, _, _, _, info = env.step(a)
    assert info["held_s"] == 0.0
    for plain_array, switched_array in zip(plain, _state(env), strict=True):
        np.testing.assert_array_equal(plain_array, switched_array)

    a, b = _targets(env)
    env.step(a)
    env.step(a)
    assert not np.array_equal(plain[0], env.data.qpos)  # the other order ends elsewhere


def test_the_earlier_a_plan_takes_over_the_closer_the_arm_gets_to_its_target(env):
    distances = []
    for physics_step in (0, 8, 45, 50):  # 0, 16, 90 and 100 ms into the period
        a, b = _targets(env)
        env.take_over_at(physics_step, a)
        observation, *_ = env.step(b)
        distances.append(float(np.linalg.norm(observation["agent_pos"][:3] - b[:3])))
    assert distances == sorted(distances) and len(set(distances)) == 4


def test_a_takeover_changes_only_the_step_it_was_set_for(env):
    a, b = _targets(env)
    env.take_over_at(20, a)
    env.step(b)
    _, _, _, _, info = env.step(b)
    assert "held_s" not in info  # the next step is a plain one again


def test_with_nothing_committed_the_arm_holds_still_and_the_time_is_counted(env):
    observation, _ = env.reset(seed=SEED)
    start = observation["joint_positions"].copy()
    for _ in range(3):
        env.take_over_at(50, None)
        observation, _, _, _, info = env.step(observation["agent_pos"])
        assert info["held_s"] == pytest.approx(0.1)
    np.testing.assert_allclose(observation["joint_positions"], start, atol=1e-9)

    env.take_over_at(20, None)  # held 40 ms, then a target takes over for the period's last 60 ms
    observation, _, _, _, info = env.step(_offset(observation["agent_pos"], [0.02, 0.0, 0.0]))
    assert info["held_s"] == pytest.approx(0.04)
    assert np.abs(observation["joint_positions"] - start).max() > 1e-3


def test_a_hold_after_motion_slows_the_arm_within_its_limits_instead_of_stopping_it_dead(env):
    a, _ = _targets(env)
    far = _offset(a, [0.05, 0.05, 0.0])
    env.step(a)
    env.step(far)
    moving = np.abs(env.data.qvel[:7]).max()
    env.take_over_at(50, None)
    env.step(far)
    after_one = np.abs(env.data.qvel[:7]).max()
    env.take_over_at(50, None)
    env.step(far)
    after_two = np.abs(env.data.qvel[:7]).max()
    assert moving > after_one > after_two  # decelerating, not stopped in one physics step


@pytest.mark.parametrize("physics_step", [-1, 51, 2.5, True, "8"])
def test_a_takeover_outside_the_period_is_refused(env, physics_step):
    env.reset(seed=SEED)
    with pytest.raises(ValueError, match=r"physics_step: expected an int in \[0, 50\]"):
        env.take_over_at(physics_step, None)


def test_a_takeover_needs_a_reset_and_a_valid_target():
    fresh = PandaClutterEnv("concept", "full", point_cloud_size=64)
    with pytest.raises(gym.error.ResetNeeded, match="take_over_at: expected a reset"):
        fresh.take_over_at(10, None)
    fresh.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        fresh.take_over_at(10, np.zeros(3))
    fresh.close()
