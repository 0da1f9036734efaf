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

The walk is sequential in the waypoints (each step starts from the last one's joint angles), so what is
batched is the plans: `predict` takes a batch (the candidates of a rung) and does each waypoint's
arithmetic for all of them at once, MuJoCo's kinematics one plan after the other (MuJoCo runs on the CPU;
the cost moves the results to its device). The arithmetic is the one-plan tracker's operation for
operation, so a batch gives the numbers of one plan at a time bit for bit (tests/robot checks it).

``link_spheres(model)``: `arm_model.LINK_SPHERE_COUNTS` spheres over the collision hulls of links 2-6, fitted
at load time so that every hull vertex lies inside a sphere of its link. `ArmPathPredictor` is the Panda's
`arm_model.ArmModel`, the interface the policy's cost calls (`arm_model.panda_arm_model()` builds it).
"""

from __future__ import annotations

import math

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


def _cross(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    """np.cross(a, b, axis=axis) (the same products and differences) without its per-call overhead."""
    a0, a1, a2 = (np.take(a, k, axis=axis) for k in range(3))
    b0, b1, b2 = (np.take(b, k, axis=axis) for k in range(3))
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=axis)


def _residuals(positions: np.ndarray, targets: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """(B, 6) the tracker's residuals: target positions (B, 3) and frames (B, 3, 3) from the TCP's (B, 12)
    positions and frames, the rotation as the world-frame rotation vector taking the TCP's frame to the
    target's. The arithmetic is the one-waypoint-at-a-time tracker's, operation for operation (numpy's arccos,
    which can differ from math.acos in the last bit), on Python floats: a 3x3 is too small for numpy."""
    differences = (targets @ tcp[:, 3:].reshape(-1, 3, 3).transpose(0, 2, 1)).reshape(-1, 9).tolist()
    angles = np.arccos([min(max((d[0] + d[4] + d[8] - 1.0) / 2.0, -1.0), 1.0) for d in differences]).tolist()
    rotation = []
    for d, angle in zip(differences, angles, strict=True):
        axis = (d[7] - d[5], d[2] - d[6], d[3] - d[1])
        if angle < 1e-6:
            rotation.append([a / 2.0 for a in axis])
        elif angle < np.pi - 1e-6:
            scale = angle / (2.0 * math.sin(angle))
            rotation.append([a * scale for a in axis])
        else:
            rotation.append(list(axis))
    return np.concatenate([positions - tcp[:, :3], rotation], axis=1)


class ArmPathPredictor:
    """The Panda's link spheres along a TCP path, from its current joint angles (see the module docstring).

    `predict` also takes a batch of plans (`batched`: the policy's cost hands it all the plans it needs
    predicted at once, e.g. the candidates of a rung): one walk, each waypoint's arithmetic done for every
    plan at once, the same numbers as one plan at a time.
    """

    batched = True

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
        self._weights_column = self._weights[:, None]
        self._regulariser = (POSTURE_COST**2 + DAMPING) * np.eye(7)
        self._identity = np.eye(7)

    def _kinematics(self, q: np.ndarray, rows, i: int, jac_tcp: np.ndarray, jac_body: np.ndarray,
                    bodies: np.ndarray, tcp: np.ndarray) -> None:
        """For each of `rows` b: MuJoCo's kinematics at q[b] (q (B, 7)), written at [b, i] into the TCP's
        (B, N, 6, nv) and the link bodies' (B, N, L, 6, nv) Jacobians, all bodies' (B, N, nbody, 12) positions
        and frames and the TCP's (B, N, 12) position and frame (MuJoCo fills the Jacobians in place)."""
        model, data, site = self.model, self.data, self.tcp
        for b in rows:
            data.qpos[self.qpos_indices] = q[b]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jac_tcp[b, i, :3], jac_tcp[b, i, 3:], site)
            for k, body in enumerate(self.bodies):
                mujoco.mj_jacBody(model, data, jac_body[b, i, k, :3], jac_body[b, i, k, 3:], body)
            bodies[b, i, :, :3], bodies[b, i, :, 3:] = data.xpos, data.xmat
            tcp[b, i, :3], tcp[b, i, 3:] = data.site_xpos[site], data.site_xmat[site]

    def predict(self, joints: np.ndarray, poses: np.ndarray) -> ArmPath:
        """`joints` (7,) now, `poses` (N, 9) the plan (world; waypoint 0 is where the TCP is now); or a batch
        of plans, `joints` (B, 7) and `poses` (B, N, 9), each walked from its own joint angles (an ArmPath
        with a leading B), as they would be one at a time but with the arithmetic done once per waypoint."""
        joints, poses = np.asarray(joints, dtype=np.float64), np.asarray(poses, dtype=np.float64)
        single = joints.ndim == 1
        if joints.shape[-1:] != (7,) or joints.ndim > 2:
            raise ValueError(f"joints: expected 7 joint angles in rad, got shape {joints.shape}")
        if single:
            joints, poses = joints[None], poses[None]
        if poses.ndim != 3 or poses.shape[0] != joints.shape[0] or poses.shape[-1] != 9:
            raise ValueError(f"poses: expected ({joints.shape[0]}, N, 9) world poses, one plan per row of joints, "
                             f"got shape {poses.shape}")
        path = self._walk(joints, poses)
        return ArmPath(path.centres[0], path.position_maps[0], path.joints[0]) if single else path

    def _walk(self, joints: np.ndarray, poses: np.ndarray) -> ArmPath:
        """The batched prediction: (B, 7) joints, (B, N, 9) poses -> an ArmPath of (B, N, ...) arrays."""
        rows, count = poses.shape[:2]
        nv = self.model.nv
        rotations = rot6d_to_matrix(poses[..., 3:9])
        # Plan-major, filled in place by MuJoCo at each waypoint: the joints, the TCP's and the link bodies'
        # Jacobians, every body's position and frame, the TCP's position and frame.
        path = np.empty((rows, count, 7))
        jac_tcp, jac_body = np.empty((rows, count, 6, nv)), np.empty((rows, count, len(self.bodies), 6, nv))
        bodies, tcp = np.empty((rows, count, self.model.nbody, 12)), np.empty((rows, count, 12))
        state = (jac_tcp, jac_body, bodies, tcp)
        every = range(rows)
        q = np.clip(joints, JOINT_LOWER, JOINT_UPPER)
        self._kinematics(q, every, 0, *state)
        path[:, 0] = q
        for i in range(1, count):
            # Waypoint 0 is the current state; each later one gets the tracker's iterations towards it (from
            # the kinematics of the last waypoint, then of the last iteration). A row within tolerance keeps
            # its joints, and its kinematics carry over.
            moving, last = [True] * rows, i - 1
            for _ in range(self.iterations):
                residual = _residuals(poses[:, i, :3], rotations[:, i], tcp[:, last])
                for b in range(rows):
                    # np.linalg.norm of a vector, as the tracker's check: sqrt(dot(x, x)).
                    if moving[b] and (math.sqrt(np.dot(residual[b, :3], residual[b, :3])) <= POSITION_TOLERANCE
                                      and math.sqrt(np.dot(residual[b, 3:], residual[b, 3:])) <= ROTATION_TOLERANCE):
                        moving[b] = False
                        if last < i:
                            for x in state:
                                x[b, i] = x[b, last]
                steps = [b for b in range(rows) if moving[b]]
                if not steps:
                    break
                step = self._step(jac_tcp[:, last][..., self.qpos_indices], residual, q)
                moved = np.clip(q + step, JOINT_LOWER, JOINT_UPPER)
                q = moved if len(steps) == rows else np.where(np.array(moving)[:, None], moved, q)
                self._kinematics(q, steps, i, *state)
                last = i
            path[:, i] = q
        return self._position_maps(path, jac_tcp, jac_body, bodies)

    def _step(self, jac: np.ndarray, residual: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(B, 7) one damped least-squares step of the tracker's objective per row (jac (B, 6, 7))."""
        weighted = self._weights * residual
        jac_t = jac.transpose(0, 2, 1)
        hessian = jac_t @ (self._weights_column * jac) + self._regulariser
        hessian += (DAMPING * np.einsum("bk,bk->b", residual, weighted))[:, None, None] * self._identity
        gradient = (jac_t @ weighted[..., None])[..., 0] + POSTURE_COST**2 * (self.nominal_q - q)
        return np.linalg.solve(hessian, gradient[..., None])[..., 0]

    def _position_maps(self, path: np.ndarray, jac_tcp: np.ndarray, jac_body: np.ndarray,
                       bodies: np.ndarray) -> ArmPath:
        """The links' motion per unit of TCP target motion at every waypoint of every row at once: the
        step's gain (7, 3) on the position residual, and each sphere centre's Jacobian."""
        rows, count = path.shape[:2]
        flat = rows * count
        # Contiguous, as the arrays of one plan at a time were: einsum and matmul then run the same kernels,
        # summing in the same order.
        jac_tcp = np.ascontiguousarray(jac_tcp.reshape(flat, 6, -1)[..., self.qpos_indices])
        jac_body = np.ascontiguousarray(jac_body.reshape(flat, len(self.bodies), 6, -1)[..., self.qpos_indices])
        at_spheres = bodies.reshape(flat, -1, 12)[:, self.sphere_bodies]
        origins, frames = at_spheres[..., :3], np.ascontiguousarray(at_spheres[..., 3:]).reshape(flat, -1, 3, 3)
        weighted_jac = jac_tcp * self._weights[:, None]
        hessian = np.einsum("nki,nkj->nij", jac_tcp, weighted_jac) + self._regulariser
        gain = np.linalg.solve(hessian, weighted_jac[:, :3].transpose(0, 2, 1))  # (flat, 7, 3)
        lever = np.einsum("nsij,sj->nsi", frames, self.sphere_offsets)
        # A point c on a body moves by J_p(body) dq + omega x (c - body origin), omega = J_r(body) dq.
        arm = jac_body[:, self._body_of_sphere]  # (flat, S, 6, 7)
        jac_sphere = arm[:, :, :3] - _cross(lever[..., None], arm[:, :, 3:], axis=2)
        maps = jac_sphere @ gain[:, None]
        shape = (rows, count, len(self.sphere_bodies))
        return ArmPath((origins + lever).reshape(*shape, 3), maps.reshape(*shape, 3, 3), path)
