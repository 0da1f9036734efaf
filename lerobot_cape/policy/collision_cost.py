"""The collision cost that guides denoising, and the penetration the prior-quality check reads.

The end-effector is a set of spheres fixed in the tool (TCP) frame: the paper's single sphere of radius
r_eef at the TCP, or `HAND_SPHERES`, which cover the Panda hand and its fingers and are placed by each
waypoint's 6-D rotation, so that guidance can also turn the hand; "hand_wrist_sphere" adds the paper's
sphere to the hand and wrist spheres, for a partial (wrist-camera) cloud. With `arm_links` the arm's links
join the cost too (full-body guidance): spheres over links 2-6, placed along the plan from the
observation's joint angles as the env's tracker would move them (`ArmLinkSpheres`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from lerobot_cape.constants import OBS_JOINTS
from lerobot_cape.policy import work
from lerobot_cape.policy.diffusion import PointCloud
from lerobot_cape.policy.trajectory import linear_interpolate
from lerobot_cape.robot.arm_model import ArmModel, panda_arm_model
from lerobot_cape.rotations import rot6d_to_matrix_torch

# The Panda hand in the TCP frame (z along the fingers towards their tips, y across the fingers; the
# frame of the `tcp` site of lerobot_cape/robot/panda_model.py, which the state's 6-D rotation
# describes): (x, y, z, radius) in metres. Fitted to the vertices of Franka's collision hulls of the hand
# and fingers in that model (hand: x +-0.032, y -0.104..0.100, z -0.129..-0.037; fingers: y +-0.040..0.066,
# z -0.045..0.009): every vertex lies inside a sphere (tests/policy/test_prior_quality.py checks it on the
# model). The last sphere reaches the back of the hand, 0.157 m behind the TCP (its fin, 0.156 m).
HAND_SPHERES: tuple[tuple[float, float, float, float], ...] = (
    (0.0, 0.053, -0.018, 0.032),  # left finger
    (0.0, -0.053, -0.018, 0.032),  # right finger
    (0.0, 0.0, -0.083, 0.053),  # palm, centre
    (0.0, 0.07, -0.083, 0.053),  # palm, left end
    (0.0, -0.07, -0.083, 0.053),  # palm, right end
    (0.0, 0.0, -0.125, 0.032),  # back of the hand at the flange
)
# Link 7, rigid with the hand, in the same frame (its hull: x +-0.044, y -0.054..0.088 with the fin,
# z -0.158..-0.104): for "hand_wrist", where the arm's own collisions start at the wrist.
LINK7_SPHERES: tuple[tuple[float, float, float, float], ...] = (
    (0.0, -0.015, -0.132, 0.056),
    (0.0, 0.045, -0.132, 0.056),
)
COLLISION_GEOMETRIES = ("sphere", "hand", "hand_wrist", "hand_wrist_sphere")


def end_effector_spheres(geometry: str, sphere_radius: float) -> tuple[Tensor, Tensor]:
    """(S, 3) sphere centres in the TCP frame and (S,) radii of `geometry` ("sphere": the paper's)."""
    if geometry == "sphere":
        return torch.zeros(1, 3), torch.tensor([sphere_radius])
    if geometry in ("hand", "hand_wrist", "hand_wrist_sphere"):
        spheres = torch.tensor(HAND_SPHERES + (LINK7_SPHERES if geometry != "hand" else ()))
        if geometry == "hand_wrist_sphere":
            spheres = torch.cat([spheres, torch.tensor([[0.0, 0.0, 0.0, sphere_radius]])])
        return spheres[:, :3], spheres[:, 3]
    raise ValueError(f"collision_geometry: expected one of {COLLISION_GEOMETRIES}, got {geometry!r}")


def sphere_centres(poses: Tensor, offsets: Tensor) -> Tensor:
    """(..., 9) world poses and (S, 3) offsets in the TCP frame -> (..., S, 3) sphere centres in metres."""
    positions = poses[..., :3].unsqueeze(-2)
    if offsets.shape[0] == 1 and not offsets.any():
        return positions  # the paper's sphere at the TCP: no rotation needed
    rotations = rot6d_to_matrix_torch(poses[..., 3:9])
    return positions + torch.einsum("...ij,sj->...si", rotations, offsets.to(poses))


_BOUND_SLACK = 1e-6  # m, far above float32 rounding of distances under a metre (~1e-7 m)


def nearest_obstacle_distance(centres: Tensor, point_cloud: PointCloud, within: float | None = None,
                              steps: Tensor | None = None) -> Tensor:
    """(B, M, 3) points -> (B, M) distance to the nearest real cloud point (inf for an empty cloud).

    With `steps` (M,) (control periods after the observation at which the arm is at each point) and a cloud
    with moving points (`PointCloud.motion`), each point meets the moving points where they will be then,
    rounded to a whole period (`motion.ObstacleMotion.seconds`): time-indexed guidance.

    With `within` (m), distances beyond `within` may come back as inf: what a cost max(0, r - d) with
    r <= within needs, found faster (the nearest-point search stops there). The search bound has a
    micrometre of slack over `within`, so every distance the cost can see is the float32 one it was.

    The paper uses PyTorch3D's Chamfer distance; the cloud's nearest-point index (k-d trees on the CPU,
    `lerobot_cape.policy.nearest`) does the same one-sided nearest neighbour without the dependency. The
    nearest point is found without autograd and the distance to it recomputed with autograd: the same
    gradient as differentiating the min over all P distances, at a fraction of the cost.
    """
    if steps is not None and point_cloud.motion is not None and point_cloud.points.shape[1] > 0:
        return _time_indexed_distance(centres, point_cloud, within, steps)
    if point_cloud.points.shape[1] == 0:
        # Kept attached to `centres` so that a cost built on it still has a (zero) gradient.
        return centres[..., 0] * 0.0 + torch.inf
    points = point_cloud.points.to(centres.dtype)
    work.count("nearest_queries")
    work.count("nearest_points", centres.shape[0] * centres.shape[1])
    with torch.no_grad():
        bound = None if within is None else within + _BOUND_SLACK
        nearest_index = point_cloud.nearest_index().query(centres, bound).to(points.device)
    beyond = nearest_index < 0
    nearest_point = points.gather(1, nearest_index.clamp(min=0).unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    # The spatial distance (a space-time query's time coordinates are equal, so its first three are the gap).
    gap = (centres - nearest_point)[..., :3]
    nearest = torch.where(beyond, torch.inf, torch.linalg.vector_norm(gap, dim=-1))
    if point_cloud.has_real_points_in_every_row():
        return nearest
    # A point with no real point in the cloud (all masked) is infinitely far: no cost.
    empty = ~point_cloud.mask.any(dim=1, keepdim=True)
    return torch.where(empty, torch.inf, nearest)


def _time_indexed_distance(centres: Tensor, point_cloud: PointCloud, within: float | None, steps: Tensor) -> Tensor:
    """`nearest_obstacle_distance` against the static points and the moving points where they will be.

    The moving points of every whole period ahead are one cloud in space-time (`PointCloud.space_time`: x, y,
    z and the period's time, scaled so far apart that no search crosses periods), so one search answers
    every query at its own time; the distance is the spatial one (the time coordinates are equal).
    """
    # With `keep_now`, the moving points count where they are now too: a plan may not count on them leaving.
    static = nearest_obstacle_distance(centres, point_cloud if point_cloud.motion.keep_now
                                       else point_cloud.static_part(), within)
    periods = steps.detach().round().clamp(max=point_cloud.motion.periods_ahead()).long()
    times = point_cloud.space_time_coordinates().to(centres)[periods.to(centres.device)]
    queries = torch.cat([centres, times.view(1, -1, 1).expand(centres.shape[0], -1, 1)], dim=-1)
    # The moving points' extra clearance (`moving_margin`): they count as that much nearer, for an arm that
    # reaches a waypoint later than planned, or an obstacle that does not keep its course.
    margin = point_cloud.motion.margin
    moving = nearest_obstacle_distance(queries, point_cloud.space_time(), None if within is None else within + margin)
    return torch.minimum(static, moving - margin)


def waypoint_steps(count: int, per_waypoint: int = 1, spheres: int = 1) -> Tensor:
    """The `steps` of `count` poses sampled `per_waypoint` per segment from waypoint 0, each with `spheres`
    sphere centres (waypoint j is j control periods after the observation)."""
    return (torch.arange(count, dtype=torch.float32) / per_waypoint).repeat_interleave(spheres)


class _Placed(dict):
    """Constant tensors of the cost (sphere offsets, radii) placed on the device and in the dtype of the poses
    they meet: made once for each, not at every call, and their largest radius read once, not from the
    device at every call (a host synchronisation on a GPU)."""

    def like(self, name: str, tensor: Tensor, other: Tensor) -> Tensor:
        key = (name, other.device, other.dtype)
        if key not in self:
            self[key] = tensor.to(device=other.device, dtype=other.dtype)
        return self[key]

    def grown(self, name: str, radii: Tensor, margin: float, like: Tensor) -> tuple[Tensor, float]:
        """`radii` grown by `margin`, placed like `like`, and the largest of them (m, the search's bound)."""
        key = (name, like.device, like.dtype, margin)
        if key not in self:
            grown = radii.to(like.dtype) + margin
            self[key] = (grown.to(like.device), float(grown.max()))
        return self[key]


class ArmLinkSpheres:
    """The arm's link spheres along whole plans, first order in the waypoint positions.

    An `robot.arm_model.ArmModel` (the Panda's: `robot.arm_path.ArmPathPredictor`) walks each plan from
    the observation's joint angles (`PointCloud.arm_joints`) and gives every link sphere's centre at every
    waypoint with the 3x3 map from the waypoint's position to it; the centres of a nearby plan are that
    prediction moved by the maps, so the cost's gradient turns a link's collision into a step of the
    waypoint (the tracker then moves the link away). A prediction is kept with the cloud
    (`PointCloud.arm_paths`) and made again for a plan once one of its waypoints has moved more than
    `trust_radius` (m) from the plan it was made for: a 1 cm move of a waypoint is predicted within
    0.5 mm by the maps. Only the first `waypoints` waypoints get links: they are what the arm reaches
    before the next few re-plans, which predict again from the joint angles then (a prediction costs
    ~40 us per waypoint of Python and MuJoCo calls for one plan; an `ArmModel` with `batched = True`, as
    the Panda's, gets all the plans that need one in one call, e.g. a rung's candidates, for little more).
    The prediction runs on the CPU (MuJoCo); its results are moved to the poses' device once per call.
    """

    def __init__(self, waypoints: int = 12, trust_radius: float = 0.03, arm: ArmModel | None = None):
        # Built here, not at import: the Panda's model needs MuJoCo, which only arm_links needs.
        self.predictor = arm if arm is not None else panda_arm_model()
        self.radii = torch.as_tensor(self.predictor.radii, dtype=torch.float32)
        self.placed = _Placed()
        self.waypoints = waypoints
        self.trust_radius = trust_radius

    def centres(self, poses: Tensor, point_cloud: PointCloud) -> Tensor:
        """(B, N, 9) world poses of whole plans (waypoint 0: now) -> (B, L, S, 3) link sphere centres (m) at
        their first L = min(N, `waypoints`) waypoints."""
        joints = point_cloud.arm_joints
        if joints is None or joints.shape != (poses.shape[0], 7):
            got = "none" if joints is None else f"shape {tuple(joints.shape)}"
            raise ValueError(f"{OBS_JOINTS}: expected the arm's joint angles ({poses.shape[0]}, 7) for the arm "
                             f"links' guidance (arm_links), got {got}")
        poses = poses[:, : self.waypoints]
        positions = poses[..., :3]
        key = tuple(poses.shape)
        if key not in point_cloud.arm_paths:
            spheres = len(self.radii)
            point_cloud.arm_paths[key] = (torch.full_like(positions, torch.inf),
                                          positions.new_zeros(*positions.shape[:2], spheres, 3),
                                          positions.new_zeros(*positions.shape[:2], spheres, 3, 3))
        anchor, centres, maps = point_cloud.arm_paths[key]
        stale = torch.linalg.vector_norm(positions.detach() - anchor, dim=-1).amax(dim=1) > self.trust_radius
        # The cost's one host synchronisation: which plans to predict again (on the CPU: MuJoCo's kinematics).
        rows = stale.nonzero().flatten().tolist()
        if rows:
            work.count("arm_predictions", len(rows) * poses.shape[1])
            now = joints[rows].detach().cpu().double().numpy()
            plans = poses[rows].detach().cpu().double().numpy()
            if getattr(self.predictor, "batched", False):  # all the stale plans in one walk
                path = self.predictor.predict(now, plans)
                predicted = path.centres, path.position_maps
            else:
                paths = [self.predictor.predict(q, plan) for q, plan in zip(now, plans, strict=True)]
                predicted = np.stack([p.centres for p in paths]), np.stack([p.position_maps for p in paths])
            index = torch.tensor(rows, device=poses.device)
            anchor[index] = positions[index].detach()
            centres[index] = torch.as_tensor(predicted[0], dtype=poses.dtype).to(poses.device)
            maps[index] = torch.as_tensor(predicted[1], dtype=poses.dtype).to(poses.device)
        return centres + torch.einsum("bnsij,bnj->bnsi", maps, positions - anchor)


class SphereCollisionCost:
    """L_guidance of the paper: sum over waypoints (and spheres) of max(0, r + epsilon - d(c)).

    d(c) is the distance from a sphere centre c (metres) to the nearest real point of the cloud. With the
    paper's geometry there is one sphere of radius r_eef at the waypoint position p. Masked points are
    ignored; an empty cloud (no points, or an all-zero mask) costs 0.

    Args:
        sphere_radius: r_eef (m), the paper's sphere (geometry "sphere").
        safety_margin: epsilon (m), added to every sphere's radius.
        positions_in_metres: maps a normalised trajectory (B, N, d) to its positions (B, N, 3) in metres,
            differentiably, so that the gradient reaches the normalised trajectory.
        poses_in_world: the same for the whole pose (B, N, 9); needed by the "hand" geometry only.
        geometry: "sphere" (the paper's) or "hand" (`HAND_SPHERES`, turned by the waypoint's rotation).
        arm_links: add the arm's links 2-6 (`ArmLinkSpheres`; needs `poses_in_world` and the cloud's
            `arm_joints`).
        arm_margin: epsilon (m) of the link spheres.
        first_step: control periods from the observation to the trajectory's first pose (Diffusion
            Policy's chunk starts n_obs_steps - 1 periods before it), for a cloud with moving points.
        points_per_segment: poses the cost samples per segment (interpolated towards the next waypoint), the
            sum divided by it; 1: the waypoints alone (the paper's). The arm links stay at the waypoints.
    """

    def __init__(
        self,
        sphere_radius: float,
        safety_margin: float,
        positions_in_metres: Callable[[Tensor], Tensor],
        poses_in_world: Callable[[Tensor], Tensor] | None = None,
        geometry: str = "sphere",
        arm_links: bool = False,
        arm_margin: float = 0.015,
        first_step: int = 0,
        points_per_segment: int = 1,
    ):
        self.points_per_segment = points_per_segment
        self.offsets, self.radii = end_effector_spheres(geometry, sphere_radius)
        self.placed = _Placed()
        self._at_tcp = self.offsets.shape[0] == 1 and not self.offsets.any()  # the paper's sphere
        if (geometry != "sphere" or arm_links) and poses_in_world is None:
            raise ValueError(f"poses_in_world: expected a callable for geometry {geometry!r} or arm_links, got None")
        self.arm = ArmLinkSpheres() if arm_links else None
        self.arm_margin = arm_margin
        self.first_step = first_step
        self.geometry = geometry
        self.clearance = sphere_radius + safety_margin
        self.safety_margin = safety_margin
        self.positions_in_metres = positions_in_metres
        self.poses_in_world = poses_in_world

    def __call__(self, tau: Tensor, point_cloud: PointCloud) -> Tensor:
        """(B, N, d) normalised trajectories -> (B,) cost in metres."""
        poses = None if self.geometry == "sphere" and self.arm is None else self.poses_in_world(tau)
        k = self.points_per_segment
        along = (lambda x: x) if k == 1 else (lambda x: linear_interpolate(x, (x.shape[1] - 1) * k + 1))
        if self.geometry == "sphere":
            positions = along(self.positions_in_metres(tau))
            if point_cloud.points.shape[1] == 0:
                return positions.sum(dim=(1, 2)) * 0.0
            steps = self._steps(positions.shape[1], point_cloud, k)
            distance = nearest_obstacle_distance(positions, point_cloud, within=self.clearance, steps=steps)
            cost = torch.relu(self.clearance - distance).sum(dim=-1) / k
        else:
            cost = self.penetration(along(poses), point_cloud, self.safety_margin, k).sum(dim=(1, 2)) / k
        if self.arm is None or not point_cloud.has_real_points():
            return cost
        return cost + self.arm_penetration(poses, point_cloud, self.arm_margin).sum(dim=(1, 2))

    def _steps(self, count: int, point_cloud: PointCloud, per_waypoint: int = 1, spheres: int = 1) -> Tensor | None:
        """The control periods after the observation of `count` poses (None for a cloud that does not move)."""
        if point_cloud.motion is None:
            return None
        return (waypoint_steps(count, per_waypoint, spheres) + self.first_step).clamp(min=0)

    def penetration(self, poses: Tensor, point_cloud: PointCloud, margin: float, per_waypoint: int = 1) -> Tensor:
        """(B, M, 9) world poses -> (B, M, S): how far (m) each sphere, grown by `margin`, enters the cloud.
        The poses are a plan's from waypoint 0, `per_waypoint` per segment (for a cloud with moving points)."""
        centres = (poses[..., :3].unsqueeze(-2) if self._at_tcp
                   else sphere_centres(poses, self.placed.like("offsets", self.offsets, poses)))
        batch, count, spheres, _ = centres.shape
        radii, reach = self.placed.grown("radii", self.radii, margin, poses)
        steps = self._steps(count, point_cloud, per_waypoint, spheres)
        distance = nearest_obstacle_distance(centres.reshape(batch, count * spheres, 3), point_cloud, within=reach,
                                             steps=steps)
        return torch.relu(radii - distance.view(batch, count, spheres))

    def arm_penetration(self, plans: Tensor, point_cloud: PointCloud, margin: float,
                        segments: int | None = None, points_per_segment: int = 1) -> Tensor:
        """(B, N, 9) whole plans (world) -> (B, M, S) how far each link sphere, grown by `margin`, enters the
        cloud: at the waypoints that have links (`ArmLinkSpheres.waypoints`), or at `points_per_segment`
        samples per segment along the first `segments` of them (the centres interpolated between
        waypoints, as the check samples the hand's)."""
        centres = self.arm.centres(plans, point_cloud)
        batch, count, spheres, _ = centres.shape
        per_waypoint = 1
        if segments is not None:
            segments = min(segments, count - 1)
            samples = segments * points_per_segment + 1
            centres = linear_interpolate(centres[:, : segments + 1].flatten(2), samples).view(batch, samples, spheres, 3)
            per_waypoint = points_per_segment
        radii, reach = self.arm.placed.grown("radii", self.arm.radii, margin, plans)
        steps = self._steps(centres.shape[1], point_cloud, per_waypoint, spheres)
        distance = nearest_obstacle_distance(centres.flatten(1, 2), point_cloud, within=reach, steps=steps)
        return torch.relu(radii - distance.view(batch, -1, spheres))
