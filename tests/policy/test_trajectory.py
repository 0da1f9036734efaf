"""The training sample and the refinement prior are built from demonstrations / plans as the paper says."""

import torch

from lerobot_cape.policy.trajectory import (
    build_training_trajectory,
    linear_interpolate,
    resample_to_horizon,
    sample_start_points,
)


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


def test_extra_start_points_come_from_later_along_the_same_demonstration_with_their_own_history():
    torch.manual_seed(0)
    # Demonstration waypoints 0..9 (value = index); the frame is waypoint 2, history H=3 pads with 0.
    history = torch.tensor([[[0.0], [1.0], [2.0]]])
    actions = torch.cat([torch.arange(3, 10.0), torch.full((3,), 9.0)]).view(1, -1, 1)  # 7 real + 3 pad
    is_pad = torch.tensor([[False] * 7 + [True] * 3])
    start, shifted, tau = sample_start_points(history, actions, is_pad, starts_per_sample=16, horizon=12)
    assert start.shape == (16, 1) and shifted.shape == (16, 3, 1) and tau.shape == (16, 12, 1)
    torch.testing.assert_close(start[0], torch.tensor([2.0]))  # the first start is the frame itself
    expected_first = build_training_trajectory(history[:, -1], actions, is_pad, horizon=12)
    torch.testing.assert_close(tau[:1], expected_first)
    assert len(set(start[:, 0].tolist())) > 3  # other starts were drawn along the rest
    for s, h, t in zip(start[:, 0], shifted[:, :, 0], tau[:, :, 0], strict=False):
        assert 2.0 <= s <= 9.0
        torch.testing.assert_close(h, s + torch.tensor([-2.0, -1.0, 0.0]))  # its own history
        assert t[0] == s and t[-1] == 9.0  # from the new start to the goal
        assert torch.all(t[1:] >= t[:-1])  # the demonstration's order, end-padded with the goal
