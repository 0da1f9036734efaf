import numpy as np

from lerobot_cape.robot.ik import solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS, load_panda_scene
from lerobot_cape.robot.tasks import seed_configuration
from lerobot_cape.rotations import pose_from_position_matrix, rot6d_to_matrix

DOWN = np.diag([1.0, -1.0, -1.0])


def reach(position):
    pose = pose_from_position_matrix(np.asarray(position, float), DOWN)
    result = solve_ik(pose, seed_configuration(pose))
    assert result.reached
    return result.q


def test_fk_returns_the_tcp_pose_as_position_and_6d_rotation():
    kinematics = PandaKinematics()
    pose = kinematics.fk(HOME_QPOS)
    assert pose.shape == (9,)
    np.testing.assert_allclose(pose[:3], [0.30689, 0.0, 0.48688], atol=1e-4)
    np.testing.assert_allclose(rot6d_to_matrix(pose[3:]), DOWN, atol=1e-9)


def test_a_configuration_above_the_table_within_the_height_limits_is_valid():
    assert PandaKinematics().is_valid(reach([0.5, 0.1, 0.15]))


def test_validity_rejects_a_hand_pushed_into_the_table():
    kinematics = PandaKinematics()
    q = reach([0.5, 0.1, 0.0])
    assert any("table" in pair for pair in kinematics.colliding_geom_pairs(q))
    assert not kinematics.is_self_or_table_collision_free(q)
    assert not kinematics.is_valid(q)


def test_validity_rejects_a_self_collision_even_at_an_allowed_tcp_height():
    kinematics = PandaKinematics()
    q = np.array([0.0, -0.3, 2.8, -2.8, 0.0, 1.0, 0.785])
    assert 0.05 < kinematics.tcp_position(q)[2] < 0.3
    pairs = kinematics.colliding_geom_pairs(q)
    assert pairs and not any("table" in pair for pair in pairs)
    assert not kinematics.is_valid(q)


def test_validity_rejects_tcp_heights_outside_the_workspace_and_joints_outside_limits():
    kinematics = PandaKinematics()
    assert not kinematics.is_valid(reach([0.5, 0.1, 0.35]))
    assert not kinematics.is_valid(reach([0.5, 0.1, 0.03]))
    beyond = HOME_QPOS.copy()
    beyond[3] = 0.0
    assert not kinematics.is_valid(beyond)


def test_a_model_with_obstacles_makes_the_same_checker_obstacle_aware():
    q = reach([0.5, 0.1, 0.15])
    with_obstacle = load_panda_scene(
        '<geom name="obstacle_block" type="box" pos="0.5 0.1 0.25" size="0.03 0.03 0.03" group="1"/>'
    )
    assert PandaKinematics().is_valid(q)
    assert not PandaKinematics(with_obstacle).is_valid(q)
