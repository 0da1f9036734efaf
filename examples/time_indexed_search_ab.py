"""A/B of time-indexed guidance's nearest-point search: one space-time search (the package's) against one
search per period ahead, and the static cost's single search; prints ms per query set and the largest
difference of the distances. Synthetic: 2048 points, 300 of them moving at 0.2 m/s, 256 sphere centres at
waypoints 0..31, one torch thread.

    python examples/time_indexed_search_ab.py
"""

import time

import torch

from lerobot_cape.policy.collision_cost import nearest_obstacle_distance
from lerobot_cape.policy.diffusion import PointCloud
from lerobot_cape.policy.motion import ObstacleMotion

REACH = 0.1  # m, the search bound of a sphere's cost
POINTS, MOVING = 2048, 300


def main() -> None:
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(1, POINTS, 3, generator=generator)
    velocities = torch.zeros(1, POINTS, 3)
    velocities[:, :MOVING] = 0.2
    mask = torch.ones(1, POINTS, dtype=torch.bool)
    centres = torch.rand(1, 32 * 8, 3, generator=generator)
    steps = torch.arange(32.0).repeat_interleave(8)

    def cloud() -> PointCloud:
        return PointCloud(points, mask, motion=ObstacleMotion(mask & velocities.ne(0).any(-1), velocities, 0.1, 1.0))

    def per_period(c: PointCloud) -> torch.Tensor:
        distance = nearest_obstacle_distance(centres, c.static_part(), REACH)
        seconds = c.motion.seconds(steps.round()).tolist()
        for ahead in sorted(set(seconds)):
            columns = [i for i, s in enumerate(seconds) if s == ahead]
            moved = c.ahead.setdefault(ahead, PointCloud(points + velocities * ahead, c.motion.moving))
            distance[:, columns] = torch.minimum(distance[:, columns],
                                                 nearest_obstacle_distance(centres[:, columns], moved, REACH))
        return distance

    variants = {
        "space-time (one search)": lambda c: nearest_obstacle_distance(centres, c, REACH, steps),
        "a search per period": per_period,
        "static cost": lambda c: nearest_obstacle_distance(centres, PointCloud(points, mask), REACH),
    }
    for name, search in variants.items():
        c = cloud()
        search(c)  # the trees, built once per observation
        started = time.perf_counter()
        for _ in range(200):
            search(c)
        print(f"{name}: {(time.perf_counter() - started) / 200 * 1e3:.3f} ms per query set")
    gap = (nearest_obstacle_distance(centres, cloud(), REACH, steps) - per_period(cloud())).nan_to_num(0, 0, 0)
    print(f"largest |space-time - per period| (m): {gap.abs().max().item():.2e}")


if __name__ == "__main__":
    main()
