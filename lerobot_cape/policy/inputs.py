"""Checks of the observations `select_action` receives: every problem is a ValueError naming the field."""

from __future__ import annotations

import torch
from torch import Tensor

from lerobot_cape.constants import OBS_GOAL, OBS_JOINTS, OBS_POINT_CLOUD, OBS_POINT_CLOUD_MASK, OBS_STATE
from lerobot_cape.rotations import degenerate_rot6d

# Components of two poses closer than this (in world units) count as equal.
EQUAL_POSE_TOLERANCE = 1e-4


def _require_finite(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).nonzero()[0].tolist()
        raise ValueError(f"{name}: expected finite values, got NaN or inf (first at index {bad})")


def _require_tensor(batch: dict, key: str, form: str) -> Tensor:
    if key not in batch:
        raise ValueError(f"{key}: expected a tensor of shape {form} in the batch, got no such key "
                         f"(keys: {sorted(batch)})")
    value = batch[key]
    if not isinstance(value, Tensor):
        raise ValueError(
            f"{key}: expected a tensor of shape {form}, got {type(value).__name__}; pass the observation "
            f"through the policy's preprocessor (make_pre_post_processors), which converts numpy arrays "
            f"and normalises the poses"
        )
    return value


def validate_observation(batch: dict, pose_dim: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(state, goal, point_cloud, mask) of a select_action batch, checked for presence, shape and finiteness.

    A missing `observation.point_cloud_mask` means every point is real; the returned mask is boolean.
    """
    state = _require_tensor(batch, OBS_STATE, f"(B, {pose_dim})")
    if state.dim() != 2 or state.shape[1] != pose_dim:
        raise ValueError(f"{OBS_STATE}: expected shape (B, {pose_dim}), got {tuple(state.shape)}")
    batch_size = state.shape[0]
    goal = _require_tensor(batch, OBS_GOAL, f"({batch_size}, {pose_dim})")
    if tuple(goal.shape) != (batch_size, pose_dim):
        raise ValueError(f"{OBS_GOAL}: expected shape ({batch_size}, {pose_dim}), got {tuple(goal.shape)}")
    cloud = _require_tensor(batch, OBS_POINT_CLOUD, f"({batch_size}, P, 3)")
    if cloud.dim() != 3 or cloud.shape[0] != batch_size or cloud.shape[2] != 3:
        raise ValueError(f"{OBS_POINT_CLOUD}: expected shape ({batch_size}, P, 3), got {tuple(cloud.shape)}")
    if OBS_POINT_CLOUD_MASK in batch:
        mask = _require_tensor(batch, OBS_POINT_CLOUD_MASK, f"({batch_size}, {cloud.shape[1]})")
        if tuple(mask.shape) != tuple(cloud.shape[:2]):
            raise ValueError(
                f"{OBS_POINT_CLOUD_MASK}: expected shape {tuple(cloud.shape[:2])} (one entry per point), "
                f"got {tuple(mask.shape)}"
            )
        if not ((mask == 0) | (mask == 1)).all():
            raise ValueError(f"{OBS_POINT_CLOUD_MASK}: expected values 0 (padding) or 1 (real point), got others")
        mask = mask.bool()
    else:
        mask = torch.ones(cloud.shape[:2], dtype=torch.bool, device=cloud.device)
    _require_finite(OBS_STATE, state)
    _require_finite(OBS_GOAL, goal)
    _require_finite(OBS_POINT_CLOUD, cloud)
    return state, goal, cloud, mask


def validate_joints(batch: dict, batch_size: int) -> Tensor:
    """The arm's joint angles (B, 7) that full-body guidance (`arm_links`) needs, checked."""
    joints = _require_tensor(batch, OBS_JOINTS, f"({batch_size}, 7)")
    if tuple(joints.shape) != (batch_size, 7):
        raise ValueError(f"{OBS_JOINTS}: expected shape ({batch_size}, 7) (the Panda's joint angles, rad), "
                         f"got {tuple(joints.shape)}")
    _require_finite(OBS_JOINTS, joints)
    return joints


def validate_goal_differs_from_start(start_world: Tensor, goal_world: Tensor) -> None:
    """Reject a task whose goal pose equals its start pose (in world units)."""
    equal = ((goal_world - start_world).abs() <= EQUAL_POSE_TOLERANCE).all(dim=-1)
    if equal.any():
        index = int(equal.nonzero()[0])
        raise ValueError(
            f"{OBS_GOAL}: expected a goal different from the start {OBS_STATE}, got the same pose "
            f"(batch index {index}: {goal_world[index].tolist()})"
        )


def validate_goal_in_workspace(goal_world: Tensor, low: Tensor, high: Tensor, margin: float) -> None:
    """Reject a goal position outside the training positions' bounding box [low, high] enlarged by margin."""
    position = goal_world[:, :3]
    outside = ((position < low - margin) | (position > high + margin)).any(dim=-1)
    if outside.any():
        index = int(outside.nonzero()[0])
        raise ValueError(
            f"{OBS_GOAL}: expected a goal position inside the training workspace "
            f"[{(low - margin).tolist()}, {(high + margin).tolist()}] m (dataset bounding box +/- "
            f"{margin} m), got {position[index].tolist()} (batch index {index})"
        )


def validate_goal_rotation(goal_world: Tensor) -> None:
    """Reject a goal whose 6-D rotation (world units) has a zero column or two parallel ones, as the env
    refuses such an action: it names no orientation."""
    degenerate = torch.as_tensor(degenerate_rot6d(goal_world[:, 3:9].detach().cpu().numpy()))
    if degenerate.any():
        index = int(degenerate.nonzero()[0])
        raise ValueError(
            f"{OBS_GOAL}: expected a 6-D rotation with two non-zero, non-parallel columns, got "
            f"{goal_world[index, 3:9].tolist()} (batch index {index})"
        )
