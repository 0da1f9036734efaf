"""Where the Panda's links go when its TCP follows a path: spheres over the links and their first-order motion.

The policy plans the TCP only; the arm's links follow through the env's tracker (differential IK from the
current joint angles, `ik.TcpTargetTracker`). Full-body guidance needs, for each planned waypoint, where
the links will be and how they move when the waypoint moves. `ArmPathPredictor.predict` walks the plan's
waypoints from the arm's current configuration with one damped least-squares step of the tracker's
objective per waypoint (its position and orientation costs, its weak pull to the nominal posture), and
returns the link spheres' centres at every waypoint with the 3x3 map from a waypoint's position change to
each centre's (J_sphere @ the step's position gain). Why not mink itself: its QP per waypoint, at every
guided step, costs several times these 7x7 solves on MuJoCo's Jacobians (the timings:
docs/configuration.md, `arm_links`), which stay within 0.01 rad of the tracker's joint path over a plan
(tests/robot checks it).

``link_spheres(model)``: `arm_model.LINK_SPHERE_COUNTS` spheres over the collision hulls of links 2-6, fitted
at load time so that every hull vertex lies inside a sphere of its link. `ArmPathPredictor` is the Panda's
`arm_model.ArmModel`, the interface the policy's cost calls (`arm_model.panda_arm_model()` builds it).
"""

from __future__ import annotations

import mujoco
import numpy as np

from lerobot_cape.robot.arm_model import (
    DAMPING,
    LINK_SPHERE_COUNTS,
    ORIENTATION_COST,
    POSITION_COST,
    POSITION_TOLERANCE,
    POSTURE_COST,
    ROTATION_TOLERANCE,
    ArmPath,
)
from lerobot_cape.robot.panda_model import (
    HOME_QPOS,
    JOINT_LOWER,
    JOINT_UPPER,
    arm_qpos_indices,
    load_panda_scene,
)
from lerobot_cape.rotations import rot6d_to_matrix


def _hull_vertices(model: mujoco.MjModel, body: str) -> np.ndarray:
    """(V, 3) vertices of `body`'s collision hull in the body frame."""
    geom = model.geom(f"{body}_c0")
    mesh = geom.dataid[0]
    start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, geom.quat)
    return model.mesh_vert[start : start + count] @ rotation.reshape(3, 3).T + geom.pos


def fit_spheres(vertices: np.ndarray, count: int, iterations: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """`count` spheres enclosing `vertices`: k-means centres (deterministic farthest-point start), each
    radius reaching the farthest vertex nearest to its centre. ((count, 3) centres, (count,) radii)."""
    centres = [vertices[np.argmax(np.linalg.norm(vertices - vertices.mean(axis=0), axis=1))]]
    for _ in range(count - 1):
        gap = np.linalg.norm(vertices[:, None] - np.array(centres)[None], axis=2).min(axis=1)
        centres.append(vertices[np.argmax(gap)])
    centres = np.array(centres)
    for _ in range(iterations):
        nearest = np.linalg.norm(vertices[:, None] - centres[None], axis=2).argmin(axis=1)
        centres = np.array([vertices[nearest == k].mean(axis=0) if (nearest == k).any() else centres[k]
                            for k in range(count)])
    distance = np.linalg.norm(vertices[:, None] - centres[None], axis=2)
    nearest = distance.argmin(axis=1)
    radii = np.array([distance[nearest == k, k].max(initial=0.0) for k in range(count)])
    return centres, radii


def link_spheres(model: mujoco.MjModel) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(body id per sphere, (S, 3) centres in their body frames, (S,) radii) for `LINK_SPHERE_COUNTS`."""
    bodies, centres, radii = [], [], []
    for body, count in LINK_SPHERE_COUNTS.items():
        c, r = fit_spheres(_hull_vertices(model, body), count)
        bodies += [model.body(body).id] * count
        centres.append(c)
        radii.append(r)
    return bodies, np.concatenate(centres), np.concatenate(radii)


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """World-frame rotation vector taking `current` to `target` (3x3 matrices)."""
    difference = target @ current.T
    angle = np.arccos(np.clip((np.trace(difference) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.array([difference[2, 1] - difference[1, 2], difference[0, 2] - difference[2, 0],
                     difference[1, 0] - difference[0, 1]])
    if angle < 1e-6:
        return axis / 2.0
    return axis * (angle / (2.0 * np.sin(angle))) if angle < np.pi - 1e-6 else axis


class ArmPathPredictor:
    """The Panda's link spheres along a TCP path, from its current joint angles (see the module docstring)."""

    def __init__(self, model: mujoco.MjModel | None = None, nominal_q: np.ndarray = HOME_QPOS, iterations: int = 1):
        self.model = model if model is not None else load_panda_scene()
        self.data = mujoco.MjData(self.model)
        self.qpos_indices = arm_qpos_indices(self.model)
        self.tcp = self.model.site("tcp").id
        self.sphere_bodies, self.sphere_offsets, self.radii = link_spheres(self.model)
        self.bodies = sorted(set(self.sphere_bodies))
        self._body_of_sphere = np.array([self.bodies.index(b) for b in self.sphere_bodies])
        self.nominal_q = np.asarray(nominal_q, dtype=np.float64)
        self.iterations = iterations
        self._weights = np.array([POSITION_COST] * 3 + [ORIENTATION_COST] * 3) ** 2
        self._regulariser = (POSTURE_COST**2 + DAMPING) * np.eye(7)
        self._jac_tcp = np.zeros((6, self.model.nv))
        self._jac_body = np.zeros((len(self.bodies), 6, self.model.nv))

    def _kinematics(self, q: np.ndarray) -> np.ndarray:
        """Sets q; the (6, 7) TCP Jacobian (and `_jac_body`, the link bodies' (B, 6, 7)) there."""
        self.data.qpos[self.qpos_indices] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jacSite(self.model, self.data, self._jac_tcp[:3], self._jac_tcp[3:], self.tcp)
        for k, body in enumerate(self.bodies):
            mujoco.mj_jacBody(self.model, self.data, self._jac_body[k, :3], self._jac_body[k, 3:], body)
        return self._jac_tcp[:, self.qpos_indices]

    def _residual(self, target_position: np.ndarray, target_rotation: np.ndarray) -> np.ndarray:
        current = self.data.site_xmat[self.tcp].reshape(3, 3)
        return np.concatenate([target_position - self.data.site_xpos[self.tcp],
                               _rotation_error(target_rotation, current)])

    def predict(self, joints: np.ndarray, poses: np.ndarray) -> ArmPath:
        """`joints` (7,) now, `poses` (N, 9) the plan (world; waypoint 0 is where the TCP is now)."""
        joints, poses = np.asarray(joints, dtype=np.float64), np.asarray(poses, dtype=np.float64)
        if joints.shape != (7,):
            raise ValueError(f"joints: expected 7 joint angles in rad, got shape {joints.shape}")
        rotations = rot6d_to_matrix(poses[:, 3:9])
        count, bodies = len(poses), self.sphere_bodies
        path, jac_tcp = np.empty((count, 7)), np.empty((count, 6, 7))
        jac_body, origins, frames = np.empty((count, len(self.bodies), 6, 7)), np.empty((count, len(bodies), 3)), \
            np.empty((count, len(bodies), 3, 3))
        q = np.clip(joints, JOINT_LOWER, JOINT_UPPER)
        jac = self._kinematics(q)
        for i in range(count):
            # Waypoint 0 is the current state; each later one gets the tracker's iterations towards it.
            for _ in range(self.iterations if i > 0 else 0):
                residual = self._residual(poses[i, :3], rotations[i])
                if (np.linalg.norm(residual[:3]) <= POSITION_TOLERANCE
                        and np.linalg.norm(residual[3:]) <= ROTATION_TOLERANCE):
                    break
                weighted = self._weights * residual
                hessian = jac.T @ (self._weights[:, None] * jac) + self._regulariser
                hessian += DAMPING * float(residual @ weighted) * np.eye(7)
                step = np.linalg.solve(hessian, jac.T @ weighted + POSTURE_COST**2 * (self.nominal_q - q))
                q = np.clip(q + step, JOINT_LOWER, JOINT_UPPER)
                jac = self._kinematics(q)
            path[i], jac_tcp[i] = q, jac
            jac_body[i] = self._jac_body[:, :, self.qpos_indices]
            origins[i] = self.data.xpos[bodies]
            frames[i] = self.data.xmat[bodies].reshape(-1, 3, 3)
        # The links' motion per unit of TCP target motion at each waypoint, all waypoints at once: the step's
        # gain (7, 3) on the position residual, and each sphere centre's Jacobian.
        weighted_jac = jac_tcp * self._weights[:, None]
        hessian = np.einsum("nki,nkj->nij", jac_tcp, weighted_jac) + self._regulariser
        gain = np.linalg.solve(hessian, weighted_jac[:, :3].transpose(0, 2, 1))  # (N, 7, 3)
        lever = np.einsum("nsij,sj->nsi", frames, self.sphere_offsets)
        # A point c on a body moves by J_p(body) dq + omega x (c - body origin), omega = J_r(body) dq.
        arm = jac_body[:, self._body_of_sphere]  # (N, S, 6, 7)
        jac_sphere = arm[:, :, :3] - np.cross(lever[..., None], arm[:, :, 3:], axis=2)
        return ArmPath(origins + lever, jac_sphere @ gain[:, None], path)
