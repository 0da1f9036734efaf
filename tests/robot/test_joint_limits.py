"""The tracked arm moves within Franka's published torque, velocity and acceleration limits."""

import mujoco
import numpy as np
import pytest

from lerobot_cape.data.demonstrations import DemonstrationGenerator
from lerobot_cape.robot.ik import TcpTargetTracker, solve_ik
from lerobot_cape.robot.panda_model import (
    ACCELERATION_LIMIT,
    TORQUE_LIMIT,
    VELOCITY_LIMIT,
    load_panda_scene,
)
from lerobot_cape.robot.tasks import sample_tcp_pose, seed_configuration


@pytest.fixture(scope="module")
def model():
    return load_panda_scene()


def _track(model, q0, targets):
    """Runs the tracker's servo targets through MuJoCo; yields (data, tracked step) per physics step."""
    data = mujoco.MjData(model)
    data.qpos[:] = data.ctrl[:] = q0
    mujoco.mj_forward(model, data)
    tracker = TcpTargetTracker()
    tracker.reset(q0)
    for target in targets:
        tracked = tracker.track(data.qpos.copy(), target, data.qvel.copy())
        for control in tracked.controls:
            data.ctrl[:] = control
            mujoco.mj_step(model, data)
            yield data, tracked


def _start(seed):
    pose = sample_tcp_pose(np.random.default_rng(seed), (0.1, 0.25))
    return pose, solve_ik(pose, seed_configuration(pose)).q


def test_steps_towards_a_far_target_stay_within_the_limits_at_every_physics_step(model):
    pose, q0 = _start(0)
    far = pose.copy()
    far[:3] += [0.25, -0.3, 0.1]
    velocity_before = np.zeros(7)
    peak = {"torque": np.zeros(7), "velocity": np.zeros(7), "acceleration": np.zeros(7)}
    limited = []
    for data, tracked in _track(model, q0, [far] * 15):
        peak["torque"] = np.maximum(peak["torque"], np.abs(data.actuator_force))
        peak["velocity"] = np.maximum(peak["velocity"], np.abs(data.qvel))
        acceleration = (data.qvel - velocity_before) / model.opt.timestep
        peak["acceleration"] = np.maximum(peak["acceleration"], np.abs(acceleration))
        velocity_before = data.qvel.copy()
        limited.append(tracked.velocity_limited or tracked.acceleration_limited)
    # Strictly below the torque limit: the clamp in the actuator never had to act.
    assert np.all(peak["torque"] < TORQUE_LIMIT)
    assert np.all(peak["velocity"] <= VELOCITY_LIMIT)
    assert np.all(peak["acceleration"] <= ACCELERATION_LIMIT)
    assert any(limited), "a 0.4 m jump must be slowed by the limits"
    assert np.max(peak["velocity"] / VELOCITY_LIMIT) > 0.9, "the arm moves near full speed"


def _distance_to_polyline(point, polyline):
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
    return float(np.min(np.linalg.norm(a + t[:, None] * ab - point, axis=1)))


def test_demonstrations_replay_within_1_mm_of_their_path_without_being_limited(model):
    generator = DemonstrationGenerator()
    tcp = model.site("tcp").id
    for index in range(3):
        demonstration = generator.generate(seed=0, index=index)
        path = demonstration.poses[:, :3]
        targets = list(demonstration.poses[1:]) + [demonstration.poses[-1]] * 5
        worst, limited = 0.0, False
        for data, tracked in _track(model, demonstration.joint_positions[0], targets):
            mujoco.mj_kinematics(model, data)
            worst = max(worst, _distance_to_polyline(data.site_xpos[tcp], path))
            limited |= tracked.velocity_limited or tracked.acceleration_limited
        assert worst < 1e-3, f"demonstration {index}: {1e3 * worst:.2f} mm off its path"
        assert not limited


def test_near_targets_are_not_limited_and_ik_reachability_is_reported_apart(model):
    pose, q0 = _start(1)
    near = pose.copy()
    near[:3] += [0.005, 0.0, -0.005]
    steps = {id(tracked): tracked for _, tracked in _track(model, q0, [near] * 3)}
    assert all(s.ik.reached and not s.velocity_limited and not s.acceleration_limited for s in steps.values())
