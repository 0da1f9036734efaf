"""Obstacle point clouds: surface sampling (full regime), depth back-projection (wrist regime), fixed size.

Surface sampling is analytic for the two primitive shapes (no mesh library needed). Every cloud the
environment returns has exactly P rows: real points first with mask 1, then padding
rows of zeros with mask 0. A cloud with more than P points is subsampled uniformly at random without
replacement, from the environment's `np_random`, so a seeded episode sees the same cloud.
"""

from __future__ import annotations

import numpy as np

from lerobot_cape.envs.scenes import BOX, Obstacle

# Faces of a box in its local frame: (normal axis, sign). The bottom face (-z) rests on the table,
# cannot be seen or touched, and is left out.
_BOX_FACES = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0), (2, 1.0))


def _box_face_areas(size: np.ndarray) -> np.ndarray:
    hx, hy, hz = size
    by_axis = {0: 4 * hy * hz, 1: 4 * hx * hz, 2: 4 * hx * hy}
    return np.array([by_axis[axis] for axis, _ in _BOX_FACES])


def exposed_area(obstacle: Obstacle) -> float:
    """Area of the surfaces above the table (all but the bottom face), m^2."""
    size = np.asarray(obstacle.size)
    if obstacle.kind == BOX:
        return float(_box_face_areas(size).sum())
    radius, half_height = size
    return float(2 * np.pi * radius * 2 * half_height + np.pi * radius**2)


def _sample_box_surface(size: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    areas = _box_face_areas(size)
    face = rng.choice(len(_BOX_FACES), size=n, p=areas / areas.sum())
    points = rng.uniform(-1.0, 1.0, size=(n, 3)) * size
    for index, (axis, sign) in enumerate(_BOX_FACES):
        on_face = face == index
        points[on_face, axis] = sign * size[axis]
    return points


def _sample_cylinder_surface(size: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    radius, half_height = size
    side_area, cap_area = 2 * np.pi * radius * 2 * half_height, np.pi * radius**2
    on_side = rng.uniform(size=n) < side_area / (side_area + cap_area)
    angle = rng.uniform(0.0, 2 * np.pi, size=n)
    # sqrt makes points uniform over the cap's area rather than crowded at its centre.
    r = np.where(on_side, radius, radius * np.sqrt(rng.uniform(size=n)))
    z = np.where(on_side, rng.uniform(-half_height, half_height, size=n), half_height)
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=-1)


def sample_obstacle_surfaces(obstacles: tuple[Obstacle, ...], n_points: int, rng: np.random.Generator) -> np.ndarray:
    """(n_points, 3) world points uniform over the exposed surface of all obstacles (area-weighted)."""
    if not obstacles or n_points <= 0:
        return np.zeros((0, 3))
    areas = np.array([exposed_area(o) for o in obstacles])
    counts = rng.multinomial(n_points, areas / areas.sum())
    clouds = []
    for obstacle, count in zip(obstacles, counts, strict=True):
        size = np.asarray(obstacle.size, dtype=np.float64)
        sampler = _sample_box_surface if obstacle.kind == BOX else _sample_cylinder_surface
        local = sampler(size, int(count), rng)
        clouds.append(local @ obstacle.rotation().T + np.asarray(obstacle.position))
    return np.concatenate(clouds, axis=0)


def fixed_size_cloud(points: np.ndarray, n_points: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Pads with zero rows (mask 0) or randomly subsamples to exactly `n_points` rows.

    Returns float32 `(cloud (n_points, 3), mask (n_points,))`.
    """
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(points) > n_points:
        points = points[np.sort(rng.choice(len(points), size=n_points, replace=False))]
    cloud = np.zeros((n_points, 3), dtype=np.float32)
    mask = np.zeros(n_points, dtype=np.float32)
    cloud[: len(points)] = points
    mask[: len(points)] = 1.0
    return cloud, mask


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """One int64 per voxel (21 bits per axis, so any point within 10 km at 1 cm voxels packs)."""
    cells = np.floor(points / voxel_size).astype(np.int64) + (1 << 20)
    return (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]


class VoxelCloud:
    """A point cloud accumulated over views, one point per voxel, so it stops growing once seen.

    Written here rather than taken from open3d: a few lines of NumPy against a heavy dependency.
    """

    def __init__(self, voxel_size: float):
        self.voxel_size = voxel_size
        self.points = np.zeros((0, 3))
        self._keys = np.zeros(0, dtype=np.int64)  # sorted

    def add(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        keys = _voxel_keys(points, self.voxel_size)
        keys, first = np.unique(keys, return_index=True)
        new = ~np.isin(keys, self._keys, assume_unique=True)
        if not new.any():
            return
        order = np.sort(first[new])
        self.points = np.concatenate([self.points, points[order]], axis=0)
        self._keys = np.union1d(self._keys, keys[new])


def depth_to_camera_points(depth: np.ndarray, fovy_deg: float) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) points in MuJoCo's camera frame (x right, y up, looking along -z)."""
    height, width = depth.shape
    focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
    u = (np.arange(width) + 0.5 - width / 2) / focal
    v = (np.arange(height) + 0.5 - height / 2) / focal
    x = u[None, :] * depth
    y = -v[:, None] * depth
    return np.stack([x, y, -depth], axis=-1)


def depth_to_world_points(
    depth: np.ndarray, fovy_deg: float, cam_pos: np.ndarray, cam_mat: np.ndarray, max_depth: float
) -> np.ndarray:
    """World points of the pixels closer than `max_depth` (farther ones hit nothing the camera can see)."""
    valid = (depth > 0) & (depth < max_depth)
    local = depth_to_camera_points(depth, fovy_deg)[valid]
    return local @ np.asarray(cam_mat).reshape(3, 3).T + np.asarray(cam_pos)
