"""How a camera's obstacle points move: each frame's connected parts registered against the previous frame.

A camera's cloud has new points every frame, so a point cannot be followed from one frame to the next (the
full regime's tracked rows can; `lerobot_cape.policy.motion.PointIdentityMotion`). What can be followed is a
part: the frame's points split into connected parts (points within `link_distance` of each other; an
obstacle, or obstacles that touch in the view), and each part registered against the previous frame of the
same camera by a translation (trimmed point-to-point ICP, the nearest previous point of each part point, the
`trim` nearest fraction kept). A part that moved registers at its displacement; a still one at zero, where
its points already lie on the previous frame's. A still part whose view changed (the camera moved and saw
more or less of it) can register elsewhere too, but its points were already close to the previous frame's:
a part counts as moving only if the registration brought its points `min_improvement` times closer than
they were. Then velocity = displacement / time between the frames, kept between `min_speed` and
`max_speed` (faster is a failed registration).

Measured on the wrist camera of 20 crossing validation episodes (380 frames, against the obstacles' true
motion): 75 % of the points on a moving obstacle get a velocity, 2.6 % of the others do (without the
improvement test 86 % and 11 %); the velocities given are 0.074 m/s off on average (the obstacles move at
0.2 m/s on average), from a tail of poorly registered parts: the median speed is 0.99 of the true one
(quartiles 0.90-1.03) and the median direction 8 degrees off, but one in ten is more than 40 degrees off. On a
regular grid moving along a flat face, nearest-point registration converges slowly and tells less than the
motion (tests/perception/test_part_motion.py). Point-to-plane registration (normals from the previous frame)
was tried: 0.128 m/s off; 30 iterations instead of 10: 0.085.
Translation only: an obstacle that turns is followed frame by frame; a face seen alone moving along itself
shows no motion (nothing in the frame tells). About 8-20 ms a frame on this machine (the 96 x 96 wrist view).

Written here rather than taken from Open3D (its ICP registers whole clouds, and it is not a dependency): a
part's translation is a few nearest-point queries of scipy's k-d tree.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


class PartMotion:
    """Per-point velocities (m/s) of one camera's successive frames of obstacle points (see the module
    docstring). `update(points, time)` takes each frame in time order; `reset()` starts a new episode."""

    def __init__(self, link_distance: float = 0.025, min_points: int = 10, min_speed: float = 0.05,
                 max_speed: float = 1.0, min_improvement: float = 1.5, trim: float = 0.8, iterations: int = 10):
        for name, value in (("link_distance", link_distance), ("max_speed", max_speed)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < np.inf:
                raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
        if isinstance(min_speed, bool) or not isinstance(min_speed, int | float) or not 0 <= min_speed < max_speed:
            raise ValueError(f"min_speed: expected m/s in [0, max_speed {max_speed}), got {min_speed!r}")
        if isinstance(min_improvement, bool) or not isinstance(min_improvement, int | float) or min_improvement < 1:
            raise ValueError(f"min_improvement: expected a ratio >= 1, got {min_improvement!r}")
        if isinstance(trim, bool) or not isinstance(trim, int | float) or not 0 < trim <= 1:
            raise ValueError(f"trim: expected a fraction in (0, 1], got {trim!r}")
        for name, value in (("min_points", min_points), ("iterations", iterations)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive int, got {value!r}")
        self.link_distance, self.min_points = float(link_distance), min_points
        self.min_speed, self.max_speed = float(min_speed), float(max_speed)
        self.min_improvement, self.trim, self.iterations = float(min_improvement), float(trim), iterations
        self.reset()

    def reset(self) -> None:
        self._previous: tuple[float, cKDTree] | None = None

    def update(self, points: np.ndarray, time: float) -> np.ndarray:
        """(n, 3) world points of a frame taken at `time` (s) -> (n, 3) float32 velocities, zero for the points
        of parts not seen moving (and for every point of the first frame, or of a frame at the same time)."""
        if time is None or isinstance(time, bool) or not np.isfinite(time):
            raise ValueError(f"time: expected the frame's time in seconds, got {time!r}")
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        velocities = np.zeros_like(points)
        previous = self._previous
        if previous is not None and time < previous[0]:
            raise ValueError(f"time: expected frames in non-decreasing time (last {previous[0]} s), got {time} s")
        if previous is not None and time > previous[0] and len(points) and previous[1].n:
            elapsed, tree = time - previous[0], previous[1]
            labels = self._parts(points)
            for part in np.unique(labels):
                members = np.flatnonzero(labels == part)
                if len(members) < self.min_points:
                    continue
                velocity = self._registered_velocity(points[members], tree, elapsed)
                if velocity is not None:
                    velocities[members] = velocity
        if previous is None or time > previous[0]:
            self._previous = (float(time), cKDTree(points))
        return velocities.astype(np.float32)

    def _parts(self, points: np.ndarray) -> np.ndarray:
        pairs = cKDTree(points).query_pairs(self.link_distance, output_type="ndarray")
        n = len(points)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        return connected_components(graph, directed=False)[1]

    def _trimmed_mean(self, distances: np.ndarray) -> float:
        return float(distances[distances <= np.quantile(distances, self.trim)].mean())

    def _registered_velocity(self, part: np.ndarray, tree: cKDTree, elapsed: float) -> np.ndarray | None:
        """The part's velocity, or None where it registers at (near) zero, too fast, or no better than unmoved."""
        shift = np.zeros(3)  # maps the part now onto where it was
        before = self._trimmed_mean(tree.query(part)[0])
        for _ in range(self.iterations):
            distances, nearest = tree.query(part + shift)
            kept = distances <= np.quantile(distances, self.trim)
            step = (tree.data[nearest[kept]] - (part[kept] + shift)).mean(axis=0)
            shift += step
            if np.linalg.norm(step) < 1e-4:
                break
        after = self._trimmed_mean(tree.query(part + shift)[0])
        velocity = -shift / elapsed
        speed = float(np.linalg.norm(velocity))
        if not self.min_speed <= speed <= self.max_speed or before < self.min_improvement * after:
            return None
        return velocity
