"""Robot-obstacle contact and clearance queries on a layout's MuJoCo model."""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.robot.panda_model import hand_geom_ids, obstacle_geom_ids, robot_geom_ids


class ContactMonitor:
    """Which robot geoms touch obstacles now, and how far the robot is from the nearest obstacle."""

    def __init__(self, model: mujoco.MjModel, clearance_range: float = 0.5):
        self.model = model
        self.clearance_range = clearance_range
        self.robot_ids = robot_geom_ids(model)
        self.obstacle_ids = obstacle_geom_ids(model)
        self._is_robot = np.zeros(model.ngeom, dtype=bool)
        self._is_robot[self.robot_ids] = True
        self._is_hand = np.zeros(model.ngeom, dtype=bool)
        self._is_hand[hand_geom_ids(model)] = True
        self._is_obstacle = np.zeros(model.ngeom, dtype=bool)
        self._is_obstacle[self.obstacle_ids] = True
        # Obstacle geoms are named obstacle_<index in the layout>.
        self.obstacle_index = {g: int(model.geom(g).name.split("_")[-1]) for g in self.obstacle_ids}
        self._pairs = np.array(
            [(r, o) for r in self.robot_ids for o in self.obstacle_ids], dtype=int
        ).reshape(-1, 2)

    def robot_obstacle_contact(self, data: mujoco.MjData) -> tuple[float, bool]:
        """(signed distance of the deepest robot-obstacle contact, or +inf without one; whether a
        hand or finger geom is in such a contact) in `data.contact`, i.e. what the last `mj_step`,
        `mj_forward` or `mj_collision` found."""
        if data.ncon == 0:
            return np.inf, False
        geoms = data.contact.geom[: data.ncon]
        a, b = geoms[:, 0], geoms[:, 1]
        robot_obstacle = (self._is_robot[a] & self._is_obstacle[b]) | (self._is_obstacle[a] & self._is_robot[b])
        if not robot_obstacle.any():
            return np.inf, False
        hand = (self._is_hand[a] | self._is_hand[b]) & robot_obstacle
        return float(data.contact.dist[: data.ncon][robot_obstacle].min()), bool(hand.any())

    def touched_obstacles(self, data: mujoco.MjData) -> tuple[int, ...]:
        """Layout indices (sorted) of the obstacles some robot geom touches in `data.contact`; a layout's moving
        obstacles are numbered after its static ones (`moving_obstacles_xml`)."""
        geoms = data.contact.geom[: data.ncon]
        touched = {self.obstacle_index[int(o)] for r, o in (*geoms, *geoms[:, ::-1])
                   if self._is_robot[r] and self._is_obstacle[o]}
        return tuple(sorted(touched))

    def clearance(self, data: mujoco.MjData) -> float:
        """Smallest signed robot-obstacle distance (m), capped at `clearance_range`.

        Bounding spheres order the pairs and prune them: a pair whose spheres are farther apart
        than the best distance found so far cannot be closer, so few exact queries are made.
        """
        if len(self._pairs) == 0:
            return self.clearance_range
        centres = data.geom_xpos
        radii = self.model.geom_rbound
        r, o = self._pairs[:, 0], self._pairs[:, 1]
        bound = np.linalg.norm(centres[r] - centres[o], axis=1) - radii[r] - radii[o]
        best = self.clearance_range
        for index in np.argsort(bound):
            if bound[index] >= best:
                break
            distance = mujoco.mj_geomDistance(self.model, data, int(r[index]), int(o[index]), best, None)
            best = min(best, distance)
        return float(best)

    def obstacles_closer_than(self, data: mujoco.MjData, distance: float) -> set[int]:
        """Layout indices of the obstacles some robot geom comes closer to than `distance`."""
        if len(self._pairs) == 0:
            return set()
        r, o = self._pairs[:, 0], self._pairs[:, 1]
        bound = np.linalg.norm(data.geom_xpos[r] - data.geom_xpos[o], axis=1)
        bound -= self.model.geom_rbound[r] + self.model.geom_rbound[o]
        close = set()
        for robot_geom, obstacle_geom in self._pairs[bound < distance]:
            if self.obstacle_index[obstacle_geom] in close:
                continue
            if mujoco.mj_geomDistance(self.model, data, int(robot_geom), int(obstacle_geom), distance, None) < distance:
                close.add(self.obstacle_index[obstacle_geom])
        return close
