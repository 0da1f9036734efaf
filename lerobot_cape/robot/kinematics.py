"""Forward kinematics and configuration validity of the Panda, straight from a MuJoCo model.

API
---
``PandaKinematics(model=None)``: wraps an `MjModel` (default: the bare robot + table scene) and its
own `MjData`. Pass a model built with obstacles (`panda_scene_xml(extra_worldbody=...)`) and the
same checker rejects obstacle contacts too, which makes it usable for obstacle-aware planning.
- ``fk(q) -> (9,)`` TCP pose (position + 6-D rotation, `lerobot_cape.rotations`).
- ``tcp_position(q) -> (3,)``.
- ``in_joint_limits(q) -> bool``.
- ``colliding_geom_pairs(q) -> list[(name, name)]``: contacts involving a robot geom (self, table,
  obstacles); for diagnostics.
- ``is_valid(q) -> bool``: joint limits, no robot contact (self-collision, table, obstacles),
  TCP height within [MIN_TCP_HEIGHT, MAX_TCP_HEIGHT]. Costs one `mj_kinematics` + `mj_collision`.
- ``is_self_or_table_collision_free(q)`` is `is_valid` without the height and limit checks.

Only the 7 arm joints are set; any other qpos (e.g. free obstacles) stays at the model's qpos0.
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.robot.panda_model import (
    JOINT_LOWER,
    JOINT_UPPER,
    arm_qpos_indices,
    load_panda_scene,
    robot_geom_ids,
)
from lerobot_cape.robot.workspace import tcp_height_ok
from lerobot_cape.rotations import pose_from_position_matrix


class PandaKinematics:
    def __init__(self, model: mujoco.MjModel | None = None):
        self.model = model if model is not None else load_panda_scene()
        self.data = mujoco.MjData(self.model)
        self.qpos_indices = arm_qpos_indices(self.model)
        self.tcp_site_id = self.model.site("tcp").id
        self._is_robot_geom = np.zeros(self.model.ngeom, dtype=bool)
        self._is_robot_geom[robot_geom_ids(self.model)] = True

    def _set(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,):
            raise ValueError(f"q: expected 7 joint angles in rad, got shape {q.shape}")
        self.data.qpos[self.qpos_indices] = q
        mujoco.mj_kinematics(self.model, self.data)

    def tcp_position(self, q: np.ndarray) -> np.ndarray:
        self._set(q)
        return self.data.site_xpos[self.tcp_site_id].copy()

    def fk(self, q: np.ndarray) -> np.ndarray:
        self._set(q)
        rotation = self.data.site_xmat[self.tcp_site_id].reshape(3, 3)
        return pose_from_position_matrix(self.data.site_xpos[self.tcp_site_id], rotation)

    def in_joint_limits(self, q: np.ndarray) -> bool:
        return bool(np.all(q >= JOINT_LOWER) and np.all(q <= JOINT_UPPER))

    def _robot_contacts(self) -> list[int]:
        mujoco.mj_collision(self.model, self.data)
        geoms = self.data.contact.geom[: self.data.ncon]
        return [i for i, (a, b) in enumerate(geoms) if self._is_robot_geom[a] or self._is_robot_geom[b]]

    def colliding_geom_pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        self._set(q)
        contacts = self._robot_contacts()
        geoms = self.data.contact.geom
        return [(self.model.geom(geoms[i][0]).name, self.model.geom(geoms[i][1]).name) for i in contacts]

    def is_self_or_table_collision_free(self, q: np.ndarray) -> bool:
        self._set(q)
        return not self._robot_contacts()

    def is_valid(self, q: np.ndarray) -> bool:
        if not self.in_joint_limits(q):
            return False
        self._set(q)
        if not tcp_height_ok(self.data.site_xpos[self.tcp_site_id]):
            return False
        return not self._robot_contacts()
