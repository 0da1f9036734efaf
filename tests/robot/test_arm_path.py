"""The link spheres along a TCP path: where the env's tracker puts the arm, and how the links move with
the waypoints (what full-body guidance differentiates)."""

import numpy as np
import pytest

from lerobot_cape.robot.arm_path import LINK_SPHERE_COUNTS, ArmPathPredictor, _hull_vertices, fit_spheres
from lerobot_cape.robot.ik import POSITION_TOLERANCE, ROTATION_TOLERANCE, TcpTargetTracker
from lerobot_cape.robot.kinematics import PandaKinematics
from lerobot_cape.robot.panda_model import HOME_QPOS


def _path(seed: int, waypoints: int = 32) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q0 = HOME_QPOS + rng.uniform(-0.3, 0.3, 7)
    start = PandaKinematics().fk(q0)
    goal = start.copy()
    goal[:3] += rng.uniform(-0.3, 0.3, 3)
    return q0, np.linspace(start, goal, waypoints)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_predicted_joint_path_is_the_env_trackers_along_the_waypoints(seed):
    q0, poses = _path(seed)
    predicted = ArmPathPredictor().predict(q0, poses).joints
    tracker, q = TcpTargetTracker(), q0.copy()
    for i in range(1, len(poses)):
        q = tracker._ik._iterate(poses[i], q, tracker.nominal_q, tracker.iterations, POSITION_TOLERANCE,
                                 ROTATION_TOLERANCE).q
        # One damped least-squares step per waypoint of the tracker's own objective (mink's weighting).
        assert np.abs(predicted[i] - q).max() < 0.02, i
    assert np.array_equal(predicted[0], q0)


def test_the_position_maps_predict_how_the_links_move_when_a_waypoint_moves():
    q0, poses = _path(0)
    predictor = ArmPathPredictor()
    path = predictor.predict(q0, poses)
    moved = poses.copy()
    moved[10:, :3] += np.array([0.0, 0.01, 0.0])  # the plan from waypoint 10 on, 1 cm aside
    again = predictor.predict(q0, moved)
    shift = again.centres[10] - path.centres[10]
    assert np.abs(shift).max() > 0.003  # the links do move
    assert np.abs(shift - path.position_maps[10] @ np.array([0.0, 0.01, 0.0])).max() < 1e-3


def test_every_vertex_of_links_2_to_6_lies_inside_one_of_its_spheres():
    model = ArmPathPredictor().model
    for body, count in LINK_SPHERE_COUNTS.items():
        vertices = _hull_vertices(model, body)
        centres, radii = fit_spheres(vertices, count)
        inside = np.linalg.norm(vertices[:, None] - centres[None], axis=2) <= radii + 1e-9
        assert inside.any(axis=1).all(), body
        assert radii.max() < 0.08, body  # the hulls are 0.11 m thick: spheres stay close to them


def test_the_sphere_centres_are_on_the_arm_at_the_predicted_configuration():
    q0, poses = _path(1)
    predictor = ArmPathPredictor()
    path = predictor.predict(q0, poses)
    kinematics = PandaKinematics()
    kinematics._set(path.joints[-1])
    for sphere, body in enumerate(predictor.sphere_bodies):
        rotation = kinematics.data.xmat[body].reshape(3, 3)
        expected = kinematics.data.xpos[body] + rotation @ predictor.sphere_offsets[sphere]
        assert np.allclose(path.centres[-1, sphere], expected, atol=1e-9)


def test_wrong_joint_angles_are_refused_naming_the_field():
    _, poses = _path(0)
    with pytest.raises(ValueError, match=r"joints: expected 7 joint angles"):
        ArmPathPredictor().predict(np.zeros(6), poses)
