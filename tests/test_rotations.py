"""The 6-D rotation convention every component shares (first two columns of R)."""

import numpy as np
import pytest
import torch

from lerobot_cape import rotations


def _random_rotations(n, seed=0):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return rotations.quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))


def test_rot6d_round_trips_rotation_matrices():
    r = _random_rotations(50)
    assert np.allclose(rotations.rot6d_to_matrix(rotations.matrix_to_rot6d(r)), r, atol=1e-12)


def test_rot6d_is_the_first_two_columns():
    r = _random_rotations(1)[0]
    assert np.allclose(rotations.matrix_to_rot6d(r), np.concatenate([r[:, 0], r[:, 1]]))


def test_torch_and_numpy_decoders_agree_on_unnormalised_input():
    x = np.random.default_rng(1).normal(size=(20, 6))
    expected = rotations.rot6d_to_matrix(x)
    got = rotations.rot6d_to_matrix_torch(torch.tensor(x)).numpy()
    assert np.allclose(got, expected, atol=1e-10)
    assert np.allclose(np.linalg.det(got), 1.0)


def test_quaternion_round_trip_keeps_scalar_first_convention():
    r = _random_rotations(30, seed=2)
    q = rotations.matrix_to_quat(r)
    assert np.all(q[:, 0] >= 0)
    assert np.allclose(rotations.quat_to_matrix(q), r, atol=1e-10)
    # 90 deg about z, scalar first.
    quarter = rotations.quat_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    assert np.allclose(quarter @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_extrinsic_xyz_euler_is_roll_pitch_yaw():
    roll, pitch, yaw = 0.3, -0.2, 1.1
    r = rotations.euler_to_matrix(np.array([roll, pitch, yaw]), "xyz")
    rz = rotations.euler_to_matrix(np.array([0.0, 0.0, yaw]), "xyz")
    ry = rotations.euler_to_matrix(np.array([0.0, pitch, 0.0]), "xyz")
    rx = rotations.euler_to_matrix(np.array([roll, 0.0, 0.0]), "xyz")
    assert np.allclose(r, rz @ ry @ rx)
    # Intrinsic ZYX equals extrinsic xyz with the angles reversed.
    assert np.allclose(rotations.euler_to_matrix(np.array([yaw, pitch, roll]), "ZYX"), r)


def test_bad_euler_order_and_zero_quaternion_are_rejected_by_name():
    with pytest.raises(ValueError, match="order"):
        rotations.euler_to_matrix(np.zeros(3), "xyy")
    with pytest.raises(ValueError, match="quaternion"):
        rotations.quat_to_matrix(np.zeros(4))


def test_rotation_angle_between_measures_geodesic_distance():
    a = rotations.matrix_to_rot6d(np.eye(3))
    b = rotations.matrix_to_rot6d(rotations.euler_to_matrix(np.array([0.0, 0.0, 0.5])))
    assert np.isclose(rotations.rotation_angle_between(a, b), 0.5)
