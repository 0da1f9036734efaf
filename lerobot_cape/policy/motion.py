"""Where the obstacle points will be: their velocities from successive clouds, and time-indexed clouds.

With `obstacle_motion = "point_identity"` the policy reads each cloud point's velocity from the previous
observation's cloud, row for row: for a cloud whose rows are tracked surface points (the benchmark's full
regime carries fixed samples with each obstacle; a motion-capture or object-model pipeline does the same),
the difference of a row over the time between the two observations is that point's velocity. A row that
was padding in either cloud, or moved slower than `min_speed`, is static. It does not apply to a camera's
cloud, whose rows are new points every frame (there it would read noise as motion). For a camera's cloud,
`obstacle_motion = "observed"` reads the velocities the camera pipeline estimated instead
(`observation.point_cloud_velocity`, one per row; `lerobot_cape.perception.part_motion`).

The collision cost then checks each waypoint against where the points will be when the arm gets there
(time-indexed guidance): waypoint j of a plan, j control periods after the observation, meets the moving
points shifted by their velocity times min(j * period, `horizon_s`), and the static points as they are.
Extrapolation is linear and capped: an obstacle that turns back is not predicted, and later waypoints are
planned again with fresher clouds before the arm reaches them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

OBSTACLE_MOTIONS = ("none", "point_identity", "point_identity_keep_now", "observed")


def validate_motion_settings(obstacle_motion: str, motion_horizon_s: float, control_period_s: float,
                             moving_margin: float = 0.0) -> None:
    """The moving-obstacle fields of a policy config (`CapeConfig`, `CapeDPGuidanceConfig`), refused by name."""
    if obstacle_motion not in OBSTACLE_MOTIONS:
        raise ValueError(f"obstacle_motion: expected one of {OBSTACLE_MOTIONS}, got {obstacle_motion!r}")
    for name, value in (("motion_horizon_s", motion_horizon_s), ("control_period_s", control_period_s)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
            raise ValueError(f"{name}: expected a finite number of seconds > 0, got {value!r}")
    if isinstance(moving_margin, bool) or not isinstance(moving_margin, (int, float)) or not 0 <= moving_margin < 1:
        raise ValueError(f"moving_margin: expected metres in [0, 1), got {moving_margin!r}")
    if moving_margin and obstacle_motion == "none":
        raise ValueError(f"moving_margin: expected 0 with obstacle_motion 'none' (only points the cloud shows moving "
                         f"get it), got {moving_margin!r}")


class PointIdentityMotion:
    """Per-row point velocities (m/s) from successive (B, P, 3) clouds whose rows are the same surface points."""

    def __init__(self, min_speed: float = 1e-3):
        self.min_speed = float(min_speed)
        self._points: Tensor | None = None
        self._mask: Tensor | None = None
        self._velocities: Tensor | None = None

    def reset(self) -> None:
        self._points = self._mask = self._velocities = None

    def update(self, points: Tensor, mask: Tensor, elapsed_s: Tensor) -> Tensor:
        """(B, P, 3) cloud, (B, P) bool mask and (B,) seconds since the previous cloud -> (B, P, 3) velocities.

        Zero on the first cloud, where the cloud's shape changed, where a row is padding in either cloud and
        in an environment whose elapsed time is unknown (NaN); an environment at the same time as before
        (0 s) keeps its last velocities and its last cloud."""
        points, mask = points.detach(), mask.detach().bool()
        elapsed_s = elapsed_s.to(points)
        if self._points is None or self._points.shape != points.shape:
            self._points, self._mask = points.clone(), mask.clone()
            self._velocities = torch.zeros_like(points)
            return self._velocities.clone()
        same_time = (elapsed_s == 0).view(-1, 1, 1)
        known = torch.isfinite(elapsed_s) & (elapsed_s > 0)
        velocities = (points - self._points) / torch.where(known, elapsed_s, 1.0).view(-1, 1, 1)
        moving = (mask & self._mask & known.view(-1, 1)
                  & (torch.linalg.vector_norm(velocities, dim=-1) >= self.min_speed))
        velocities = torch.where(moving.unsqueeze(-1), velocities, 0.0)
        self._velocities = torch.where(same_time, self._velocities, velocities)
        self._points = torch.where(same_time, self._points, points)
        self._mask = torch.where(same_time.view(-1, 1), self._mask, mask)
        return self._velocities.clone()


def observed_velocities(batch: dict, mask: Tensor) -> Tensor:
    """A batch's `observation.point_cloud_velocity` (B, P, 3) m/s, checked by name, zero on padding rows."""
    from lerobot_cape.constants import OBS_POINT_CLOUD_VELOCITY

    form = f"({mask.shape[0]}, {mask.shape[1]}, 3)"
    velocities = batch.get(OBS_POINT_CLOUD_VELOCITY)
    if velocities is None:
        raise ValueError(f"{OBS_POINT_CLOUD_VELOCITY}: expected a tensor of shape {form} with obstacle_motion "
                         f"'observed' (the env's or the depth step's point_cloud_velocity), got no such key")
    if not isinstance(velocities, Tensor) or tuple(velocities.shape) != (*mask.shape, 3):
        shape = tuple(velocities.shape) if isinstance(velocities, Tensor) else type(velocities).__name__
        raise ValueError(f"{OBS_POINT_CLOUD_VELOCITY}: expected a tensor of shape {form}, got {shape}")
    if not torch.isfinite(velocities).all():
        raise ValueError(f"{OBS_POINT_CLOUD_VELOCITY}: expected finite values (m/s), got NaN or inf")
    return torch.where(mask.bool().unsqueeze(-1), velocities.to(mask.device), 0.0)


@dataclass
class ObstacleMotion:
    """Which of a cloud's points move, at what velocity, and how far ahead the cost extrapolates them (the
    clouds made from it are kept with the cloud: `PointCloud.static_part`, `PointCloud.space_time`)."""

    moving: Tensor  # (B, P) bool: real points with a velocity
    velocities: Tensor  # (B, P, 3) m/s
    period_s: float  # seconds per waypoint (the control period)
    horizon_s: float  # extrapolation stops here
    keep_now: bool = False  # the moving points also where they are now, at every waypoint
    margin: float = 0.0  # m of clearance the moving points get beyond the static ones' (`moving_margin`)

    def repeated(self, k: int) -> ObstacleMotion:
        return ObstacleMotion(self.moving.repeat_interleave(k, dim=0),
                              self.velocities.repeat_interleave(k, dim=0), self.period_s, self.horizon_s,
                              self.keep_now, self.margin)

    def periods_ahead(self) -> int:
        """The last whole period whose time the extrapolation still distinguishes (later ones stop there)."""
        return math.ceil(self.horizon_s / self.period_s - 1e-9)

    def seconds(self, steps: Tensor) -> Tensor:
        """Waypoint offsets (control periods after the observation, fractional along segments) -> the capped
        extrapolation time (s) of each."""
        return (steps * self.period_s).clamp(max=self.horizon_s)


def moving_points(config, mask: Tensor, velocities: Tensor) -> ObstacleMotion | None:
    """A cloud's moving points as a policy config with the motion fields sets them; None when none moves."""
    moving = mask.bool() & velocities.ne(0).any(dim=-1)
    if not bool(moving.any()):
        return None
    return ObstacleMotion(moving, velocities, config.control_period_s, config.motion_horizon_s,
                          keep_now=config.obstacle_motion == "point_identity_keep_now",
                          margin=config.moving_margin)


# Metres per second of the time coordinate of a space-time cloud: one period (0.1 s) apart is 100 m, so a
# nearest-point search bounded by a sphere's reach, or any real scene, never pairs points of two periods.
SPACE_TIME_SCALE = 1000.0


def space_time_coordinates(motion: ObstacleMotion) -> Tensor:
    """(K + 1,) the time coordinate of periods 0..K ahead (K = `periods_ahead`), capped at the horizon."""
    return motion.seconds(torch.arange(motion.periods_ahead() + 1, dtype=torch.float32)) * SPACE_TIME_SCALE


def space_time_points(motion: ObstacleMotion, points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """(B, (K + 1) P, 4) the moving points at each period 0..K ahead with its time coordinate, and their mask
    (the static points and padding masked out)."""
    seconds = motion.seconds(torch.arange(motion.periods_ahead() + 1, dtype=torch.float32)).to(points)
    coordinates = space_time_coordinates(motion).to(points)
    moved = points.unsqueeze(1) + motion.velocities.to(points).unsqueeze(1) * seconds.view(1, -1, 1, 1)
    time = coordinates.view(1, -1, 1, 1).expand(*moved.shape[:3], 1)
    real = (mask.bool() & motion.moving).unsqueeze(1).expand(-1, len(coordinates), -1)
    return torch.cat([moved, time], dim=-1).flatten(1, 2), real.flatten(1, 2)
