"""Obstacle point clouds: surface sampling (full regime); the wrist regime's depth clouds are `lerobot_cape.perception`'s.

Surface sampling is analytic for the two primitive shapes (no mesh library needed). Every cloud the
environment returns has exactly P rows: real points first with mask 1, then padding
rows of zeros with mask 0. A cloud with more than P points is subsampled uniformly at random without
replacement, from the environment's `np_random`, so a seeded episode sees the same cloud.
"""

from __future__ import annotations

import numpy as np

from lerobot_cape.envs.scenes import BOX, Obstacle

# The wrist regime builds its cloud with the same code a real camera's frames go through.
from lerobot_cape.perception.voxels import VoxelCloud, fixed_size_cloud

__all__ = [
    "VoxelCloud", "exposed_area", "fixed_size_cloud", "sample_obstacle_surfaces", "sample_surfaces_per_obstacle"
]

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
    return np.concatenate(sample_surfaces_per_obstacle(obstacles, n_points, rng), axis=0)


def sample_surfaces_per_obstacle(
    obstacles: tuple[Obstacle, ...], n_points: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """`sample_obstacle_surfaces`'s points, one (n_i, 3) array per obstacle (the same draws)."""
    if not obstacles or n_points <= 0:
        return [np.zeros((0, 3)) for _ in obstacles]
    areas = np.array([exposed_area(o) for o in obstacles])
    counts = rng.multinomial(n_points, areas / areas.sum())
    clouds = []
    for obstacle, count in zip(obstacles, counts, strict=True):
        size = np.asarray(obstacle.size, dtype=np.float64)
        sampler = _sample_box_surface if obstacle.kind == BOX else _sample_cylinder_surface
        local = sampler(size, int(count), rng)
        clouds.append(local @ obstacle.rotation().T + np.asarray(obstacle.position))
    return clouds
