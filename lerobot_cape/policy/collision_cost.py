"""The collision cost that guides denoising: a sphere around the end-effector against an obstacle cloud."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from lerobot_cape.policy.diffusion import PointCloud


class SphereCollisionCost:
    """L_guidance of the paper: sum over waypoints of max(0, r_eef + epsilon - d(p)).

    d(p) is the distance from the waypoint position p (metres) to the nearest real point of the cloud; the
    paper uses PyTorch3D's Chamfer distance, here `torch.cdist` over (N, P) does the same one-sided nearest
    neighbour without the dependency and is fast enough for thousands of points. Masked points are ignored;
    an empty cloud (no points, or an all-zero mask) costs 0.

    Args:
        sphere_radius: r_eef (m).
        safety_margin: epsilon (m).
        positions_in_metres: maps a normalised trajectory (B, N, d) to its positions (B, N, 3) in metres,
            differentiably, so that the gradient reaches the normalised trajectory.
    """

    def __init__(
        self,
        sphere_radius: float,
        safety_margin: float,
        positions_in_metres: Callable[[Tensor], Tensor],
    ):
        self.clearance = sphere_radius + safety_margin
        self.positions_in_metres = positions_in_metres

    def __call__(self, tau: Tensor, point_cloud: PointCloud) -> Tensor:
        """(B, N, d) normalised trajectories -> (B,) cost in metres."""
        positions = self.positions_in_metres(tau)
        if point_cloud.points.shape[1] == 0:
            return positions.sum(dim=(1, 2)) * 0.0
        # The nearest point is found without autograd; the distance to it is then recomputed with autograd,
        # which has the same gradient as differentiating the min over all P distances, at a fraction of
        # the backward cost.
        with torch.no_grad():
            distances = torch.cdist(positions, point_cloud.points.to(positions.dtype))
            distances = distances.masked_fill(~point_cloud.mask.unsqueeze(1), torch.inf)
            nearest_distance, nearest_index = distances.min(dim=-1)
        nearest_point = point_cloud.points.to(positions.dtype).gather(
            1, nearest_index.unsqueeze(-1).expand(-1, -1, 3)
        )
        nearest = torch.linalg.vector_norm(positions - nearest_point, dim=-1)
        # A waypoint with no real point in the cloud (empty cloud) is infinitely far: no cost.
        nearest = torch.where(torch.isinf(nearest_distance), torch.full_like(nearest, torch.inf), nearest)
        return torch.relu(self.clearance - nearest).sum(dim=-1)
