"""The continuous 6-D rotation representation (Zhou et al., 2019) and conversions to it.

A 9-D pose is ``[x, y, z, r1, ..., r6]`` where ``r`` is the first two *columns* of the rotation
matrix, ``R[:, 0]`` then ``R[:, 1]``. The third column is their cross product after Gram-Schmidt.
Written here rather than taken from pytorch3d because the same conventions must hold in NumPy (the
environment and dataset tools) and in torch (the policy), and pytorch3d is a heavy dependency.
Quaternions are scalar-first ``[w, x, y, z]`` as in MuJoCo.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-8


def matrix_to_rot6d(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 6)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], axis=-1)


def degenerate_rot6d(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> (...) bool, True where a column is zero or the two are parallel: Gram-Schmidt then has
    no direction to keep, so the 6-D form names no rotation."""
    rot6d = np.asarray(rot6d, dtype=np.float64)
    first, second = rot6d[..., :3], rot6d[..., 3:6]
    norms = np.linalg.norm(first, axis=-1) * np.linalg.norm(second, axis=-1)
    return (norms < 1e-12) | (np.linalg.norm(np.cross(first, second), axis=-1) < 1e-6 * norms)


def rot6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; the inverse of `matrix_to_rot6d` on rotations."""
    rot6d = np.asarray(rot6d, dtype=np.float64)
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), _EPS)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), _EPS)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def rot6d_to_matrix_torch(rot6d: torch.Tensor) -> torch.Tensor:
    """Torch version of `rot6d_to_matrix`, differentiable."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=_EPS)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=_EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions [w, x, y, z] -> (..., 3, 3)."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < _EPS):
        raise ValueError("quaternion: expected non-zero norm, got a zero quaternion")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(matrix: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) [w, x, y, z] with w >= 0 (Shepperd's method, numerically stable)."""
    m = np.asarray(matrix, dtype=np.float64)
    flat = m.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, r in enumerate(flat):
        trace = np.trace(r)
        if trace > 0:
            s = 2.0 * np.sqrt(trace + 1.0)
            out[i] = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        else:
            k = int(np.argmax(np.diag(r)))
            j, n = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + r[k, k] - r[j, j] - r[n, n])
            q = np.empty(4)
            q[0] = (r[n, j] - r[j, n]) / s
            q[1 + k] = 0.25 * s
            q[1 + j] = (r[j, k] + r[k, j]) / s
            q[1 + n] = (r[n, k] + r[k, n]) / s
            out[i] = q
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out.reshape(m.shape[:-2] + (4,))


def euler_to_matrix(euler: np.ndarray, order: str = "xyz") -> np.ndarray:
    """(..., 3) angles in radians -> (..., 3, 3).

    ``order`` names the axes in the order the rotations are applied about the *fixed* (extrinsic)
    frame, lower case, e.g. ``"xyz"`` = roll, pitch, yaw as in ROS: R = Rz(yaw) Ry(pitch) Rx(roll).
    Upper case (``"XYZ"``) means intrinsic rotations about the moving axes.
    """
    axes = order.lower()
    valid = len(order) == 3 and (order.islower() or order.isupper()) and not set(axes) - set("xyz")
    if not valid or axes[0] == axes[1] or axes[1] == axes[2]:
        raise ValueError(
            f"order: expected three of x/y/z with no axis twice in a row, all lower (extrinsic) or all "
            f"upper (intrinsic), got {order!r}"
        )
    euler = np.asarray(euler, dtype=np.float64)
    if euler.shape[-1] != 3:
        raise ValueError(f"euler: expected shape (..., 3), got {euler.shape}")
    result = np.broadcast_to(np.eye(3), euler.shape[:-1] + (3, 3)).copy()
    for axis, angle in zip(axes, np.moveaxis(euler, -1, 0), strict=False):
        rotation = _axis_rotation(axis, angle)
        result = rotation @ result if order.islower() else result @ rotation
    return result


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    rows = {
        "x": [[one, zero, zero], [zero, c, -s], [zero, s, c]],
        "y": [[c, zero, s], [zero, one, zero], [-s, zero, c]],
        "z": [[c, -s, zero], [s, c, zero], [zero, zero, one]],
    }[axis]
    return np.stack([np.stack(row, -1) for row in rows], -2)


def pose_from_position_quat(position: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """Position (..., 3) + quaternion (..., 4) -> 9-D pose (..., 9)."""
    return np.concatenate([np.asarray(position, np.float64), matrix_to_rot6d(quat_to_matrix(quat_wxyz))], -1)


def pose_from_position_matrix(position: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Position (..., 3) + rotation matrix (..., 3, 3) -> 9-D pose (..., 9)."""
    return np.concatenate([np.asarray(position, np.float64), matrix_to_rot6d(matrix)], -1)


def rotation_angle_between(rot6d_a: np.ndarray, rot6d_b: np.ndarray) -> np.ndarray:
    """Geodesic angle in radians between two orientations given in 6-D form."""
    relative = np.swapaxes(rot6d_to_matrix(rot6d_a), -1, -2) @ rot6d_to_matrix(rot6d_b)
    cos = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))
