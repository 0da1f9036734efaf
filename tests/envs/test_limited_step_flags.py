"""The environment reports steps slowed by Franka's limits apart from IK unreachability."""

import numpy as np

from lerobot_cape.envs.metrics import RecordEpisodeMetrics, read_metrics
from lerobot_cape.envs.panda_clutter_env import LIMITS, PandaClutterEnv


def test_limited_step_flags_fire_on_a_far_target_not_on_a_near_one_and_are_counted(tmp_path):
    env = RecordEpisodeMetrics(PandaClutterEnv("concept", "full", max_episode_steps=2), tmp_path / "metrics.jsonl")
    observation, info = env.reset(seed=0)
    assert not any(info[f"{limit}_limited"] for limit in LIMITS)
    near = observation["agent_pos"].astype(np.float64)
    near[:3] += [0.005, 0.0, 0.005]
    _, _, _, _, info = env.step(near)
    assert not any(info[f"{limit}_limited"] for limit in LIMITS) and not info["ik_unreachable"]
    far = env.unwrapped._tcp_pose()
    far[:3] += [0.0, 0.0, 0.3]
    _, _, _, truncated, info = env.step(far)
    assert info["velocity_limited"] or info["acceleration_limited"]
    assert not info["ik_unreachable"], "a reachable target slowed by the limits is not unreachable"
    assert truncated
    record = read_metrics(tmp_path / "metrics.jsonl")[0]
    assert record["velocity_limited_steps"] + record["acceleration_limited_steps"] >= 1
    assert record["ik_unreachable_steps"] == 0
    env.close()
