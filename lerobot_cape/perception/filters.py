"""What is not an obstacle: the table plane, a keep-out box (the target object) and the robot's own body.

The robot is described by a MuJoCo model (the bundled Panda, or any MJCF a user passes): its collision
geoms, posed at the current joint positions with `mj_kinematics`, are the volume whose points are dropped.
Every geom type a robot uses is handled from the model's own fields (`geom_type`, `geom_size`, the mesh
vertices), so a model whose links are capsules and one whose links are convex meshes filter alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from lerobot_cape.perception.camera import check_rigid_transform


@dataclass(frozen=True)
class TablePlane:
    """Points with n . p - offset <= margin (on or under the table) are dropped. World frame, metres."""

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0
    margin: float = 0.01

    def __post_init__(self):
        normal = np.asarray(self.normal, dtype=np.float64)
        if (
            normal.shape != (3,)
            or not np.all(np.isfinite(normal))
            or not np.isclose(np.linalg.norm(normal), 1, atol=1e-3)
        ):
            raise ValueError(f"table_plane.normal: expected a unit 3-vector, got {self.normal!r}")
        if not (np.isfinite(self.offset) and np.isfinite(self.margin) and self.margin >= 0):
            raise ValueError(
                f"table_plane: expected a finite offset and a margin >= 0 (m), got {self.offset!r}, "
                f"{self.margin!r}"
            )

    def as_tuple(self) -> tuple[np.ndarray, float, float]:
        return np.asarray(self.normal, dtype=np.float64), float(self.offset), float(self.margin)


@dataclass(frozen=True)
class KeepOutBox:
    """An oriented box (centre, half-sizes, 4 x 4 world_from_box rotation or None for axis-aligned) whose
    points, enlarged by `margin`, are dropped: the object to grasp is the goal, not an obstacle."""

    center: tuple[float, float, float]
    half_size: tuple[float, float, float]
    rotation: tuple[tuple[float, ...], ...] | None = None
    margin: float = 0.01

    def __post_init__(self):
        center, half = np.asarray(self.center, float), np.asarray(self.half_size, float)
        if center.shape != (3,) or not np.all(np.isfinite(center)):
            raise ValueError(f"keep_out.center: expected a finite 3-vector (m), got {self.center!r}")
        if half.shape != (3,) or not np.all(np.isfinite(half)) or np.any(half < 0):
            raise ValueError(
                f"keep_out.half_size: expected three finite half-sizes >= 0 (m), got {self.half_size!r}"
            )
        if self.rotation is not None:
            matrix = np.eye(4)
            matrix[:3, :3] = np.asarray(self.rotation, dtype=float)
            check_rigid_transform("keep_out.rotation", matrix)

    def inside(self, points: np.ndarray) -> np.ndarray:
        local = points - np.asarray(self.center, dtype=np.float32)
        if self.rotation is not None:
            local = local @ np.asarray(self.rotation, dtype=np.float32)
        return np.all(np.abs(local) <= np.asarray(self.half_size, dtype=np.float32) + self.margin, axis=1)


def _signed_distance(geom_type: int, size: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Signed distance (m, negative inside) from points in a geom's frame to a primitive geom."""
    if geom_type == int(mujoco.mjtGeom.mjGEOM_SPHERE):
        return np.linalg.norm(local, axis=1) - size[0]
    if geom_type == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
        axial = np.clip(local[:, 2], -size[1], size[1])
        return np.sqrt(local[:, 0] ** 2 + local[:, 1] ** 2 + (local[:, 2] - axial) ** 2) - size[0]
    if geom_type == int(mujoco.mjtGeom.mjGEOM_BOX):
        q = np.abs(local) - size
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    if geom_type == int(mujoco.mjtGeom.mjGEOM_CYLINDER):
        q = np.stack([np.hypot(local[:, 0], local[:, 1]) - size[0], np.abs(local[:, 2]) - size[1]], axis=1)
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)
    # Ellipsoid: distance in the unit-sphere space scaled by the smallest semi-axis, a lower bound outside.
    return (np.linalg.norm(local / size, axis=1) - 1) * size.min()


def _hull_planes(vertices: np.ndarray) -> np.ndarray:
    """(F, 4) float32 distinct face planes (unit normal, offset) of the vertices' convex hull."""
    return np.unique(np.round(ConvexHull(vertices).equations, 9), axis=0).astype(np.float32)


# Edge of the hull grid's cells (m). Finer cells need fewer candidate planes per cell but cost more to build:
# at 4 mm the Panda's hulls (200-300 faces) need at most 40-60 candidates, built in about 0.2 s for all 11.
HULL_GRID_CELL = 0.004
_KEEP, _DROP, _TEST = 0, 1, 2
_HULL_GRIDS: dict[tuple, _HullGrid] = {}


class _HullGrid:
    """Which points lie within `margin` of a convex hull, answered by a grid over the hull's box.

    The hull's distance bound d(x) = max_j (n_j . x + b_j) is 1-Lipschitz, so within a cell of half-diagonal h
    around centre c it stays in d(c) +- h: a cell is all-kept (d(c) - h >= margin), all-dropped (d(c) + h <
    margin) or tested, and a tested cell's points need only the planes that can be the maximum somewhere in
    the cell (n_j . c + b_j >= d(c) - 2 h), a fifth of the faces or fewer. Exact: the same answer as all the
    faces. A 640 x 480 front frame's robot test took 6.6 ms against every face (3,417 robot points).
    Written here because no maintained library answers point-in-convex-hull queries against a margin this way.
    """

    def __init__(self, planes: np.ndarray, box_center: np.ndarray, box_half: np.ndarray, margin: float):
        cell = HULL_GRID_CELL
        self.low = (box_center - box_half - margin - cell).astype(np.float32)
        self.shape = np.ceil(2 * (box_half + margin + cell) / cell).astype(int)
        axes = [self.low[i] + cell * (np.arange(self.shape[i]) + 0.5) for i in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(np.float32)
        normals, offsets = planes[:, :3].T.copy(), planes[:, 3]

        def plane_values(points):
            # Chunks of 1024 cells stay in cache: 70 ms for 100,000 cells x 300 faces against 0.8 s in one
            # product.
            for chunk in np.array_split(points, 1 + len(points) // 1024):
                yield np.einsum("ij,jk->ik", chunk, normals) + offsets

        bound = np.concatenate([values.max(axis=1) for values in plane_values(centres)])
        half_diagonal = np.float32(np.sqrt(3) * cell / 2 + 1e-6)
        self.state = np.full(len(centres), _TEST, dtype=np.int8)
        self.state[bound - half_diagonal >= margin] = _KEEP
        self.state[bound + half_diagonal < margin] = _DROP
        tested = np.flatnonzero(self.state == _TEST)
        candidate = (
            np.concatenate(list(plane_values(centres[tested]))) >= bound[tested, None] - 2 * half_diagonal
        )
        counts = candidate.sum(axis=1)
        cell_of, plane_of = np.nonzero(candidate)
        # Each tested cell's candidates, padded by repeating its first one (a repeat cannot change the max).
        rows = np.empty((len(tested), int(counts.max()) if len(tested) else 1), dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rows[:] = plane_of[starts][:, None] if len(tested) else 0
        rows[cell_of, np.arange(len(cell_of)) - starts[cell_of]] = plane_of
        self.row = np.full(len(centres), -1, dtype=np.int32)
        self.row[tested] = np.arange(len(tested), dtype=np.int32)
        self.normals = planes[rows, :3]  # (tested cells, width, 3)
        self.offsets = planes[rows, 3]
        self.margin = np.float32(margin)

    @classmethod
    def cached(cls, planes: np.ndarray, box_center, box_half, margin: float) -> _HullGrid:
        """One grid per hull and margin in the process: every layout's model shares the robot's hulls."""
        key = (planes.tobytes(), tuple(np.round(box_center, 9)), tuple(np.round(box_half, 9)), float(margin))
        if key not in _HULL_GRIDS:
            _HULL_GRIDS[key] = cls(planes, np.asarray(box_center), np.asarray(box_half), margin)
        return _HULL_GRIDS[key]

    def within_margin(self, local: np.ndarray) -> np.ndarray:
        """Boolean mask of the points (hull frame, float32) within `margin` of the hull (or inside it)."""
        index = np.floor((local - self.low) * np.float32(1 / HULL_GRID_CELL)).astype(np.int64)
        in_grid = np.all((index >= 0) & (index < self.shape), axis=1)
        result = np.zeros(len(local), dtype=bool)
        inside = np.flatnonzero(in_grid)
        flat = np.ravel_multi_index(index[inside].T, self.shape)
        state = self.state[flat]
        result[inside[state == _DROP]] = True
        test = state == _TEST
        rows = self.row[flat[test]]
        points = local[inside[test]]
        distance = (np.einsum("nkj,nj->nk", self.normals[rows], points) + self.offsets[rows]).max(axis=1)
        result[inside[test]] = distance < self.margin
        return result


_SUPPORTED = {
    int(t)
    for t in (
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_MESH,
    )
}
_MOVING_JOINTS = {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}


def robot_collision_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Collision geoms (contype or conaffinity set) on bodies of a kinematic tree that has a hinge or slide
    joint: the robot, base included, but neither the world's static geoms (the table) nor free objects."""
    articulated_roots = {
        int(model.body_rootid[model.jnt_bodyid[j]])
        for j in range(model.njnt)
        if int(model.jnt_type[j]) in _MOVING_JOINTS
    }
    return np.array(
        [
            g
            for g in range(model.ngeom)
            if (model.geom_contype[g] or model.geom_conaffinity[g])
            and int(model.body_rootid[model.geom_bodyid[g]]) in articulated_roots
        ],
        dtype=int,
    )


class RobotBodyFilter:
    """Drops the points within `margin` of the robot's collision geometry at the given joint positions.

    Args:
        model: a MuJoCo model of the robot (`from_mjcf` loads a file); the bundled Panda is
        `panda_scene_xml()`.
        joint_names: the joints `joint_positions` lists, in order (default: every hinge and slide joint).
        geom_ids: the robot's geoms (default: `robot_collision_geoms(model)`).
        margin: metres around the geoms; covers depth noise and the visual mesh poking out of a tight hull.
    """

    def __init__(
        self, model: mujoco.MjModel, joint_names: list[str] | None = None, geom_ids=None, margin: float = 0.02
    ):
        if not (np.isfinite(margin) and margin >= 0):
            raise ValueError(f"robot_margin: expected a finite margin >= 0 (m), got {margin!r}")
        self.model, self.data, self.margin = model, mujoco.MjData(model), float(margin)
        if joint_names is None:
            joint_names = [
                model.joint(j).name for j in range(model.njnt) if int(model.jnt_type[j]) in _MOVING_JOINTS
            ]
        self.joint_names = list(joint_names)
        self._qpos = np.array(
            [model.jnt_qposadr[model.joint(name).id] for name in self.joint_names], dtype=int
        )
        self.geom_ids = robot_collision_geoms(model) if geom_ids is None else np.asarray(geom_ids, dtype=int)
        if len(self.geom_ids) == 0:
            raise ValueError("robot model: expected collision geoms on an articulated body, found none")
        self._hulls: dict[int, _HullGrid] = {}
        for g in self.geom_ids:
            geom_type = int(model.geom_type[g])
            if geom_type not in _SUPPORTED:
                raise ValueError(
                    f"robot geom {model.geom(g).name or g}: expected a sphere, capsule, box, "
                    "cylinder, ellipsoid "
                    f"or mesh, got {mujoco.mjtGeom(geom_type).name}"
                )
            if geom_type == int(mujoco.mjtGeom.mjGEOM_MESH):
                mesh = int(model.geom_dataid[g])
                start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
                self._hulls[int(g)] = _HullGrid.cached(
                    _hull_planes(model.mesh_vert[start : start + count]),
                    model.geom_aabb[g, :3],
                    model.geom_aabb[g, 3:],
                    self.margin,
                )

    @classmethod
    def from_mjcf(cls, path: str | Path, **kwargs) -> RobotBodyFilter:
        return cls(mujoco.MjModel.from_xml_path(str(path)), **kwargs)

    def pose(self, joint_positions) -> mujoco.MjData:
        """Poses the model at `joint_positions` (forward kinematics only) and returns its data."""
        q = np.asarray(joint_positions, dtype=np.float64).reshape(-1)
        if q.shape != (len(self._qpos),) or not np.all(np.isfinite(q)):
            raise ValueError(
                f"joint_positions: expected {len(self._qpos)} finite values for {self.joint_names}, "
                f"got shape {q.shape}"
            )
        self.data.qpos[self._qpos] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data

    def outside(self, points: np.ndarray, joint_positions=None) -> np.ndarray:
        """Boolean mask of the points farther than `margin` from every robot geom (posed at `joint_positions`,
        or as last posed when None)."""
        if joint_positions is not None:
            self.pose(joint_positions)
        keep = np.ones(len(points), dtype=bool)
        centers = self.data.geom_xpos[self.geom_ids].astype(np.float32)
        reach = (self.model.geom_rbound[self.geom_ids] + self.margin).astype(np.float32)
        # Squared distances to every geom centre in one product, against each geom's bounding sphere.
        squared = (
            (points * points).sum(axis=1)[:, None] - 2 * points @ centers.T + (centers * centers).sum(axis=1)
        )
        near_any = squared < reach * reach
        for column, g in enumerate(self.geom_ids):
            center = centers[column]
            near = np.flatnonzero(near_any[:, column] & keep)
            if len(near) == 0:
                continue
            # float32 throughout: a float64 (n, 3) @ (3, F) product took 9x longer here (700 vs 79 us at
            # n=500, F=200).
            local = (points[near] - center) @ self.data.geom_xmat[g].reshape(3, 3).astype(np.float32)
            if int(g) in self._hulls:
                keep[near[self._hulls[int(g)].within_margin(local)]] = False
                continue
            # The geom's bounding box in its own frame (MuJoCo's geom_aabb) rules out most of the rest
            # cheaply.
            box_center, box_half = self.model.geom_aabb[g, :3], self.model.geom_aabb[g, 3:]
            in_box = np.all(np.abs(local - box_center.astype(np.float32)) < box_half + self.margin, axis=1)
            near, local = near[in_box], local[in_box]
            size = self.model.geom_size[g].astype(np.float32)
            distance = _signed_distance(int(self.model.geom_type[g]), size, local)
            keep[near[distance < self.margin]] = False
        return keep
