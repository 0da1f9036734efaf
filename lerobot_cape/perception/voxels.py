"""Voxel downsampling by hashing, accumulation over frames and cameras, and the fixed-size cloud.

Written here rather than taken from open3d: a few lines of NumPy against a heavy dependency, and a hash
instead of a sort (np.unique sorts: about 20 ms for a 307,200-point frame on this 2-core machine, where
the hash pass below takes a few ms).
"""

from __future__ import annotations

import numpy as np

_AXIS_BITS = 21  # 21 bits per axis: any point within 10 km packs at 1 cm voxels
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
_HASH_MULTIPLIERS = (0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5)


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 per voxel of edge `voxel_size` (m)."""
    cells = np.floor(points * np.float32(1.0 / voxel_size)).astype(np.int64) + _AXIS_OFFSET
    return (cells[:, 0] << (2 * _AXIS_BITS)) | (cells[:, 1] << _AXIS_BITS) | cells[:, 2]


class _HashTable:
    """Slots for open-addressing-free deduplication: each pass keeps one point per slot, and the points whose
    voxel lost its slot to another voxel go round again with the next multiplier."""

    def __init__(self, bits: int = 20):
        self.bits = bits
        self.slots = np.empty(1 << bits, dtype=np.int64)

    def unique_indices(self, keys: np.ndarray) -> np.ndarray:
        """Indices of one point per distinct key (ascending order)."""
        candidates = np.arange(len(keys))
        kept = []
        for multiplier in _HASH_MULTIPLIERS:
            if len(candidates) == 0:
                break
            hashed = (keys[candidates].view(np.uint64) * np.uint64(multiplier)) >> np.uint64(64 - self.bits)
            slot = hashed.astype(np.int64)
            # Repeated indices: one write per slot survives, which one does not matter.
            self.slots[slot] = candidates
            winner = self.slots[slot]
            kept.append(candidates[winner == candidates])
            candidates = candidates[keys[winner] != keys[candidates]]
        if len(candidates):
            kept.append(candidates[np.unique(keys[candidates], return_index=True)[1]])
        return np.sort(np.concatenate(kept)) if kept else candidates


def voxel_downsample(points: np.ndarray, voxel_size: float, table: _HashTable | None = None):
    """(points one per voxel, their voxel keys)."""
    keys = voxel_keys(points, voxel_size)
    keep = (table or _HashTable()).unique_indices(keys)
    return points[keep], keys[keep]


class VoxelCloud:
    """A point cloud accumulated over views, one point per voxel, so it stops growing once "
    "everything is seen."""

    def __init__(self, voxel_size: float):
        if not (np.isfinite(voxel_size) and voxel_size > 0):
            raise ValueError(f"voxel_size: expected a finite size > 0 (m), got {voxel_size!r}")
        self.voxel_size = float(voxel_size)
        self.points = np.zeros((0, 3), dtype=np.float32)
        self._keys = np.zeros(0, dtype=np.int64)  # sorted
        self._table = _HashTable()

    def add(self, points: np.ndarray, keys: np.ndarray | None = None, time: float | None = None) -> None:
        """Adds the points whose voxel is new. `keys`: their `voxel_keys` at this voxel size when the points
        are already one per voxel (a `DepthPointCloud` frame), which skips hashing them again. `time` is
        unused (every voxel is kept for ever): it lets callers treat this and `TimedVoxelCloud` alike."""
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        if len(points) == 0:
            return
        if keys is None:
            points, keys = voxel_downsample(points, self.voxel_size, self._table)
        position = np.searchsorted(self._keys, keys)
        if len(self._keys):
            new = (position == len(self._keys)) | (
                self._keys[np.minimum(position, len(self._keys) - 1)] != keys
            )
        else:
            new = np.ones(len(keys), dtype=bool)
        if not new.any():
            return
        self.points = np.concatenate([self.points, points[new]], axis=0)
        order = np.argsort(keys[new])
        self._keys = np.insert(self._keys, position[new][order], keys[new][order])

    def __len__(self) -> int:
        return len(self.points)


def fixed_size_cloud(
    points: np.ndarray, n_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Pads with zero rows (mask 0) or randomly subsamples to exactly `n_points` rows.

    Returns float32 `(cloud (n_points, 3), mask (n_points,))`; real points come first, in their order.
    """
    cloud, mask, _ = fixed_size_cloud_and_velocities(points, None, n_points, rng)
    return cloud, mask


def fixed_size_cloud_and_velocities(
    points: np.ndarray, velocities: np.ndarray | None, n_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`fixed_size_cloud` (the same rows for the same generator state) and the points' (n, 3) velocities in
    the same rows, zero on padding (None: all zero)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    velocities = np.zeros_like(points) if velocities is None else np.asarray(velocities, dtype=np.float32)
    if len(points) > n_points:
        rows = np.sort(rng.choice(len(points), size=n_points, replace=False))
        points, velocities = points[rows], velocities[rows]
    cloud = np.zeros((n_points, 3), dtype=np.float32)
    mask = np.zeros(n_points, dtype=np.float32)
    moving = np.zeros((n_points, 3), dtype=np.float32)
    cloud[: len(points)] = points
    mask[: len(points)] = 1.0
    moving[: len(points)] = velocities
    return cloud, mask, moving
