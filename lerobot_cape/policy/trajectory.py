"""Pure functions that turn demonstrations and plan remainders into fixed-length trajectories."""

from __future__ import annotations

import torch
from torch import Tensor


def _gather_fractional(points: Tensor, positions: Tensor) -> Tensor:
    """Linear interpolation of `points` (B, L, d) at fractional indices `positions` (B, N).

    Not `F.interpolate`: the rows of a batch have different valid lengths (and the shorter ones are padded,
    not stretched), which it cannot express.
    """
    lower = positions.floor().long().clamp(0, points.shape[1] - 1)
    upper = (lower + 1).clamp(max=points.shape[1] - 1)
    weight = (positions - lower.to(positions.dtype)).unsqueeze(-1)
    index_shape = (-1, -1, points.shape[-1])
    low = points.gather(1, lower.unsqueeze(-1).expand(*index_shape))
    high = points.gather(1, upper.unsqueeze(-1).expand(*index_shape))
    return low + weight * (high - low)


def resample_to_horizon(points: Tensor, lengths: Tensor, horizon: int) -> Tensor:
    """The paper's (and MPD's) training normalisation of a variable-length trajectory to `horizon` waypoints.

    Args:
        points: (B, L, d); row b is valid up to `lengths[b]` (the rest is ignored).
        lengths: (B,) number of valid waypoints per row, >= 1.
        horizon: N.
    Returns:
        (B, N, d): linear interpolation by index when a row is longer than N, end-padding (its last valid
        waypoint repeated) when it is shorter; an exact copy when it has N waypoints.
    """
    steps = torch.arange(horizon, device=points.device, dtype=points.dtype).unsqueeze(0)
    last = (lengths - 1).to(points.dtype).unsqueeze(1)
    stretched = steps * last / max(horizon - 1, 1)
    padded = torch.minimum(steps, last)
    positions = torch.where(lengths.unsqueeze(1) > horizon, stretched, padded)
    return _gather_fractional(points, positions)


def linear_interpolate(points: Tensor, horizon: int) -> Tensor:
    """LinearInterpolate of Algorithm 2: (B, L, d) -> (B, N, d) by index, first and last points kept."""
    steps = torch.arange(horizon, device=points.device, dtype=points.dtype)
    positions = (steps * (points.shape[1] - 1) / max(horizon - 1, 1)).expand(points.shape[0], -1)
    return _gather_fractional(points, positions)


def build_training_trajectory(state: Tensor, actions: Tensor, action_is_pad: Tensor, horizon: int) -> Tensor:
    """The training sample: from the start point `state`, the rest of its demonstration, in N waypoints.

    Args:
        state: (B, d) the state at the sampled frame (the start point along the demonstration).
        actions: (B, L, d) the actions from that frame on (action = next waypoint; the episode's last
            action is the goal).
        action_is_pad: (B, L) True where the window runs past the end of the episode.
        horizon: N.
    Returns:
        (B, N, d): `[state, action_t, ..., last non-pad action]` resampled by `resample_to_horizon`.
    """
    points = torch.cat([state.unsqueeze(1), actions], dim=1)
    lengths = 1 + (~action_is_pad.bool()).sum(dim=1)
    return resample_to_horizon(points, lengths, horizon)


def sample_start_points(
    history: Tensor, actions: Tensor, action_is_pad: Tensor, starts_per_sample: int, horizon: int
) -> tuple[Tensor, Tensor, Tensor]:
    """The paper's start-point augmentation: `starts_per_sample` random start points per loaded window.

    One dataset sample already is a start point (its frame) with the state history before it and the
    rest of its demonstration after it. Every later waypoint of that rest is a start point too, with its
    own history inside the same window, so one loaded window yields several training trajectories. This
    keeps LeRobot's per-frame loading (about 9 ms a frame on two cores) from bounding training.

    Args:
        history: (B, H, d) states up to the frame (the frame's state last; episode-start padding repeats
            the first state, as the rollout history does).
        actions: (B, L, d) the actions from the frame on; action_is_pad: (B, L).
        starts_per_sample: k; the first of each item's k starts is the frame itself.
        horizon: N.
    Returns:
        start (B*k, d), history (B*k, H, d), tau_0 (B*k, N, d), items repeated k times in order.
    """
    batch, history_length, dim = history.shape
    sequence = torch.cat([history, actions], dim=1).repeat_interleave(starts_per_sample, dim=0)
    remaining = (1 + (~action_is_pad.bool()).sum(dim=1)).repeat_interleave(starts_per_sample)
    offset = (torch.rand(remaining.shape, device=history.device) * remaining).long().clamp(max=remaining - 1)
    offset[::starts_per_sample] = 0
    last = sequence.shape[1] - 1

    def take(first: Tensor, count: int) -> Tensor:
        index = (first.unsqueeze(1) + torch.arange(count, device=history.device)).clamp(max=last)
        return sequence.gather(1, index.unsqueeze(-1).expand(-1, -1, dim))

    shifted_history = take(offset, history_length)
    rest = take(offset + history_length - 1, actions.shape[1] + 1)
    return shifted_history[:, -1], shifted_history, resample_to_horizon(rest, remaining - offset, horizon)
