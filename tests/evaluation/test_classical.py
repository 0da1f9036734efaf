"""The classical anchors' observed-cloud validity check on the real MuJoCo Panda; path-quality metrics."""

import mujoco
import numpy as np
import pytest

from lerobot_cape.envs.contacts import ContactMonitor
from lerobot_cape.envs.metrics import mean_squared_jerk, turning_angle
from lerobot_cape.envs.mjcf import obstacles_model
from lerobot_cape.envs.point_cloud import sample_obstacle_surfaces
from lerobot_cape.envs.scenes import BOX, Obstacle
from lerobot_cape.evaluation.classical import CloudValidityChecker
from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.panda_model import HOME_QPOS


def _cluster(centre) -> Obstacle:
    return Obstacle(BOX, tuple(float(v) for v in centre), (0.04, 0.04, 0.04))


def _true_clearance(obstacle: Obstacle, q) -> float:
    """The robot's distance to the cluster's box itself, from MuJoCo's geom-geom distances."""
    monitor = ContactMonitor(obstacles_model((obstacle,)))
    data = mujoco.MjData(monitor.model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(monitor.model, data)
    return monitor.clearance(data)


@pytest.fixture(scope="module")
def checker():
    return CloudValidityChecker(clearance=0.02)


def test_cloud_check_rejects_the_hand_inside_a_cluster_and_accepts_it_5cm_clear(checker):
    rng = np.random.default_rng(0)
    home = checker.kinematics.fk(HOME_QPOS)
    q = solve_ik(np.r_[0.5, 0.0, 0.2, home[3:]], HOME_QPOS).q  # gripper down, inside the TCP height band
    tcp = checker.kinematics.tcp_position(q)
    checker.set_cloud(np.zeros((0, 3)))
    assert checker.is_valid(q)  # an empty cloud (nothing seen yet) blocks nothing
    inside = _cluster(tcp)
    checker.set_cloud(sample_obstacle_surfaces((inside,), 400, rng))
    assert not checker.is_valid(q)

    # The same cluster in front of the hand (away from the arm), moved until the hand is 5 cm from the box.
    offset = 0.2
    for _ in range(4):  # the nearest features change as the box moves, so close in on 5 cm
        offset -= _true_clearance(_cluster(tcp + [offset, 0.0, 0.0]), q) - 0.05
    clear = _cluster(tcp + [offset, 0.0, 0.0])
    assert _true_clearance(clear, q) == pytest.approx(0.05, abs=2e-3)
    checker.set_cloud(sample_obstacle_surfaces((clear,), 400, rng))
    assert checker.is_valid(q)


def test_straight_constant_speed_path_has_no_turning_and_no_jerk_and_a_zigzag_has_both():
    line = np.linspace([0.0, 0.0, 0.1], [0.5, 0.0, 0.1], 21)
    assert turning_angle(line) == pytest.approx(0.0, abs=1e-6)
    assert mean_squared_jerk(line, 0.1) == pytest.approx(0.0, abs=1e-6)
    zigzag = line + np.c_[np.zeros(21), 0.02 * (-1.0) ** np.arange(21), np.zeros(21)]
    assert turning_angle(zigzag) > 10.0 and mean_squared_jerk(zigzag, 0.1) > 100.0
    hover = np.vstack([line, line[-1] + 1e-4 * np.ones((5, 3))])  # sub-millimetre jitter at the goal
    assert turning_angle(hover) == pytest.approx(0.0, abs=1e-6)


def _observed_cloud_replans(m) -> tuple[int, int]:
    """(plans after the first, waypoints emitted) of the observed-cloud planner over 8 steps of a full-regime
    episode, whose cloud is complete from the first step."""
    import torch

    from lerobot_cape.constants import OBS_GOAL, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
    from lerobot_cape.envs.panda_clutter_env import PandaClutterEnv
    from lerobot_cape.evaluation.classical import load_classical_policy

    policy, _, _ = load_classical_policy({"planner": "ompl_observed_cloud", "m": m})
    env = PandaClutterEnv("easy", "full", layout_split="validation", render_mode=None)
    observation, _ = env.reset(seed=0)
    policy.reset()
    for _ in range(8):
        batch = {key: torch.as_tensor(observation[name])[None].float() for key, name in (
            (OBS_STATE, "agent_pos"), (OBS_GOAL, "goal"), (OBS_POINT_CLOUD, "point_cloud"),
            (OBS_POINT_CLOUD_MASK, "point_cloud_mask"))}
        observation, *_ = env.step(policy.select_action(batch)[0].numpy())
    env.close()
    return len(policy.refinement_wall_times), policy._next


def test_observed_cloud_planner_keeps_a_valid_path_and_replans_every_m_waypoints_only_when_asked():
    assert _observed_cloud_replans(None) == (0, 8)
    replans, _ = _observed_cloud_replans(2)
    assert replans == 3  # after waypoints 2, 4 and 6
