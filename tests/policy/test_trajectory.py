"""The training sample and the refinement prior are built from demonstrations / plans as the paper says."""

import torch

from lerobot_cape.policy.trajectory import build_training_trajectory, linear_interpolate, resample_to_horizon


def _ramp(length: int, dim: int = 2) -> torch.Tensor:
    return torch.arange(length, dtype=torch.float32).unsqueeze(-1).repeat(1, dim)


def test_longer_trajectory_is_linearly_interpolated_by_index_to_the_horizon():
    points = _ramp(9).unsqueeze(0)  # indices 0..8
    out = resample_to_horizon(points, torch.tensor([9]), horizon=5)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 2.0, 4.0, 6.0, 8.0]))


def test_shorter_trajectory_is_end_padded_with_its_last_waypoint():
    points = torch.cat([_ramp(3), torch.full((4, 2), 99.0)]).unsqueeze(0)  # 3 valid, then garbage
    out = resample_to_horizon(points, torch.tensor([3]), horizon=6)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 1.0, 2.0, 2.0, 2.0, 2.0]))


def test_rows_of_a_batch_are_resampled_by_their_own_length():
    points = _ramp(10).unsqueeze(0).repeat(2, 1, 1)
    out = resample_to_horizon(points, torch.tensor([10, 2]), horizon=4)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 3.0, 6.0, 9.0]))
    torch.testing.assert_close(out[1, :, 0], torch.tensor([0.0, 1.0, 1.0, 1.0]))


def test_training_trajectory_starts_at_the_state_and_ends_at_the_last_real_action():
    state = torch.tensor([[-1.0, -1.0]])
    actions = torch.cat([_ramp(4), torch.full((3, 2), 7.0)]).unsqueeze(0)  # padding repeats the last frame
    is_pad = torch.tensor([[False] * 4 + [True] * 3])
    tau = build_training_trajectory(state, actions, is_pad, horizon=8)
    torch.testing.assert_close(tau[0, :, 0], torch.tensor([-1.0, 0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0]))


def test_linear_interpolate_stretches_points_over_the_horizon_keeping_both_ends():
    points = torch.tensor([[[0.0], [1.0], [4.0]]])
    out = linear_interpolate(points, horizon=5)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.0, 0.5, 1.0, 2.5, 4.0]))
