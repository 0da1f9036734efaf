"""An accumulated voxel cloud with a time window, for scenes where obstacles move.

`VoxelCloud` keeps every voxel ever seen, so an obstacle that moves leaves its old points behind for the
rest of the episode. `TimedVoxelCloud` stamps each voxel with the last time a frame saw it occupied and
drops the voxels not seen for longer than `max_age` seconds: a moving obstacle's trail is at most
speed x max_age long, and what stays in the camera's view stays in the cloud. The price: a static obstacle
out of every camera's view for longer than `max_age` is forgotten too (a fixed camera that sees the whole
scene, like the benchmark's front camera, keeps refreshing it).

Chosen over separating static and dynamic points because it needs no motion segmentation, which a real
camera pipeline would have to estimate and get wrong; the same object serves the simulated wrist camera
and a real one (`DepthPointCloud(max_age=...)`, `DepthToPointCloudProcessorStep(voxel_max_age_s=...)`).
"""

from __future__ import annotations

import numpy as np

from lerobot_cape.perception.voxels import _HashTable, voxel_downsample


class TimedVoxelCloud:
    """One point per voxel, each voxel kept while it was seen within the last `max_age` seconds.

    `add(points, keys=None, time=t)` takes frames in non-decreasing time; a voxel seen again is re-stamped
    and keeps the newest point. `points` are in voxel-key order (deterministic). A frame may bring its points'
    velocities (`part_motion.PartMotion`); `velocities` are those of the voxels seen at the latest time, zero
    for the others (what no frame sees now is not known to move)."""

    def __init__(self, voxel_size: float, max_age: float):
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size: expected a finite size > 0 (m), got {voxel_size!r}")
        if isinstance(max_age, bool) or not isinstance(max_age, int | float) or not max_age > 0:
            raise ValueError(f"max_age: expected a number of seconds > 0, got {max_age!r}")
        self.voxel_size = float(voxel_size)
        self.max_age = float(max_age)
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._points = np.zeros((0, 3), dtype=np.float32)  # aligned with _keys
        self._stamps = np.zeros(0, dtype=np.float64)  # aligned with _keys
        self._velocities = np.zeros((0, 3), dtype=np.float32)  # aligned with _keys
        self._table = _HashTable()
        self.now = -np.inf

    @property
    def points(self) -> np.ndarray:
        return self._points

    @property
    def velocities(self) -> np.ndarray:
        """(len, 3) m/s, aligned with `points`: the velocity a frame at the latest time gave each voxel, else 0."""
        return np.where((self._stamps == self.now)[:, None], self._velocities, np.float32(0.0))

    def __len__(self) -> int:
        return len(self._keys)

    def add(self, points: np.ndarray, keys: np.ndarray | None = None, time: float | None = None,
            velocities: np.ndarray | None = None) -> None:
        """Adds a frame's points seen at `time` (s) and forgets the voxels older than `max_age`.
        `keys`: the points' `voxel_keys` when they are already one per voxel (a `DepthPointCloud` frame);
        `velocities`: (n, 3) m/s of those points (needs `keys`), or None for none seen moving."""
        if time is None or isinstance(time, bool) or not np.isfinite(time):
            raise ValueError(f"time: expected the frame's time in seconds, got {time!r}")
        if time < self.now:
            raise ValueError(f"time: expected frames in non-decreasing time (last {self.now} s), got {time} s")
        self.now = float(time)
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if velocities is not None:
            velocities = np.asarray(velocities, dtype=np.float32)
            if keys is None:
                raise ValueError("velocities: expected with the points' voxel keys (one point per voxel), got no keys")
            if velocities.shape != points.shape or not np.isfinite(velocities).all():
                raise ValueError(f"velocities: expected finite values of shape {points.shape} (one per point), got "
                                 f"shape {velocities.shape}" + ("" if velocities.shape != points.shape else
                                                               " with NaN or inf"))
        if len(points):
            if keys is None:
                points, keys = voxel_downsample(points, self.voxel_size, self._table)
            if velocities is None:
                velocities = np.zeros_like(points)
            position = np.searchsorted(self._keys, keys)
            clipped = np.minimum(position, max(len(self._keys) - 1, 0))
            seen = (position < len(self._keys)) & (self._keys[clipped] == keys) if len(self._keys) else \
                np.zeros(len(keys), dtype=bool)
            self._stamps[position[seen]] = self.now
            self._points[position[seen]] = points[seen]
            self._velocities[position[seen]] = velocities[seen]
            new = ~seen
            if new.any():
                order = np.argsort(keys[new], kind="stable")
                at = position[new][order]
                self._keys = np.insert(self._keys, at, keys[new][order])
                self._points = np.insert(self._points, at, points[new][order], axis=0)
                self._stamps = np.insert(self._stamps, at, np.full(int(new.sum()), self.now))
                self._velocities = np.insert(self._velocities, at, velocities[new][order], axis=0)
        self.expire(self.now)

    def expire(self, now: float) -> None:
        """Drops the voxels last seen before `now - max_age`."""
        keep = self._stamps >= now - self.max_age
        if not keep.all():
            self._keys, self._points, self._stamps = self._keys[keep], self._points[keep], self._stamps[keep]
            self._velocities = self._velocities[keep]
