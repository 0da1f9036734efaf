import mujoco
import numpy as np

from lerobot_cape.robot.ik import TcpTargetTracker, solve_ik
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import JOINT_LOWER, JOINT_UPPER, VELOCITY_LIMIT, load_panda_scene
from lerobot_cape.robot.tasks import sample_tcp_pose, seed_configuration
from lerobot_cape.rotations import pose_from_position_matrix, rotation_angle_between

CONTROL_PERIOD = 0.1


def test_solve_ik_reaches_poses_of_the_task_distribution():
    kinematics = PandaKinematics()
    rng = np.random.default_rng(3)
    for _ in range(10):
        pose = sample_tcp_pose(rng, (0.05, 0.3))
        result = solve_ik(pose, seed_configuration(pose))
        assert result.reached
        reached = kinematics.fk(result.q)
        assert np.linalg.norm(reached[:3] - pose[:3]) < 1e-4
        assert rotation_angle_between(reached[3:], pose[3:]) < 1e-3


def test_tracker_drives_the_simulated_arm_to_a_reachable_target_within_5mm_and_2deg():
    model = load_panda_scene()
    data = mujoco.MjData(model)
    start = sample_tcp_pose(np.random.default_rng(0), (0.1, 0.25))
    data.qpos[:] = solve_ik(start, seed_configuration(start)).q
    mujoco.mj_forward(model, data)
    target = start.copy()
    target[:3] += [0.1, -0.1, -0.05]
    tracker = TcpTargetTracker()
    for _ in range(20):
        for control in tracker.track(data.qpos.copy(), target, data.qvel.copy()).controls:
            data.ctrl[:] = control
            mujoco.mj_step(model, data)
    tcp = PandaKinematics().fk(data.qpos.copy())
    assert np.linalg.norm(tcp[:3] - target[:3]) < 5e-3
    assert np.rad2deg(rotation_angle_between(tcp[3:], target[3:])) < 2.0


def test_tracker_returns_a_best_effort_within_limits_for_an_unreachable_target():
    tracker = TcpTargetTracker()
    q = seed_configuration(sample_tcp_pose(np.random.default_rng(1), (0.1, 0.25)))
    far_away = pose_from_position_matrix(np.array([2.0, 0.0, 1.0]), np.eye(3))
    step = tracker.track(q, far_away)
    assert not step.ik.reached and step.ik.position_error > 1.0
    assert np.all(np.isfinite(step.controls))
    assert np.all(step.controls >= JOINT_LOWER) and np.all(step.controls <= JOINT_UPPER)
    rates = np.diff(np.vstack([q, step.controls]), axis=0) / CONTROL_PERIOD * (len(step.controls))
    assert np.all(np.abs(rates) <= VELOCITY_LIMIT + 1e-9)
    assert step.velocity_limited or step.acceleration_limited
