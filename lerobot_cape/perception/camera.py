"""Pinhole depth cameras: intrinsics, rigid poses, depth units, and back-projection to world points.

Conventions are those of OpenCV and of LeRobot's RealSense camera: the camera frame has x right, y down
and z along the optical axis; pixel (row v, column u) has its centre at integer (u, v); depth is the z
coordinate (not the ray length). A pose `world_from_camera` is a 4 x 4 rigid transform taking camera
points to world points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEPTH_UNITS = {"m": 1.0, "mm": 0.001}
# A rotation whose R^T R differs from the identity by more than this is not rigid (float32 round trips
# of a real pose stay below 1e-6).
RIGID_TOLERANCE = 1e-4


@dataclass(frozen=True)
class PinholeIntrinsics:
    """fx, fy: focal lengths (pixels); cx, cy: principal point (pixels, pixel centres at integers);
    width, height: image size (pixels). RealSense's `rs.intrinsics` gives fx, fy, ppx (cx), ppy (cy)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"intrinsics.{name}: expected a positive int (pixels), got {value!r}")
        for name in ("fx", "fy"):
            value = getattr(self, name)
            if not (isinstance(value, int | float | np.number) and np.isfinite(value) and value > 0):
                raise ValueError(
                    f"intrinsics.{name}: expected a finite focal length > 0 (pixels), got {value!r}"
                )
        for name, size in (("cx", self.width), ("cy", self.height)):
            value = getattr(self, name)
            if not (
                isinstance(value, int | float | np.number)
                and np.isfinite(value)
                and -0.5 <= value <= size - 0.5
            ):
                raise ValueError(
                    f"intrinsics.{name}: expected a principal point inside the image [-0.5, {size - 0.5}] "
                    f"(pixels), got {value!r}"
                )

    @classmethod
    def from_fovy(cls, fovy_deg: float, height: int, width: int) -> PinholeIntrinsics:
        """Square pixels and a centred principal point, as MuJoCo renders a camera of vertical field "
        "of view fovy."""
        focal = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)
        return cls(float(focal), float(focal), (width - 1) / 2, (height - 1) / 2, int(width), int(height))

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("fx", "fy", "cx", "cy", "width", "height")}


def check_rigid_transform(name: str, transform) -> np.ndarray:
    """`transform` as a float64 (4, 4) array, or a ValueError if it is not a rigid transform."""
    matrix = np.asarray(transform, dtype=np.float64)
    if matrix.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4 x 4 rigid transform, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    rotation = matrix[:3, :3]
    error = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if (
        error > RIGID_TOLERANCE
        or np.linalg.det(rotation) < 0
        or np.abs(matrix[3] - [0, 0, 0, 1]).max() > RIGID_TOLERANCE
    ):
        raise ValueError(
            f"{name}: expected a rigid transform (rotation with R^T R = I and det +1, last row 0 0 0 1), "
            f"got max |R^T R - I| = {error:.3g}, det {np.linalg.det(rotation):.3g}, last row "
            f"{matrix[3].tolist()}"
        )
    return matrix


def depth_scale(depth_unit: str) -> float:
    """Metres per depth value: "mm" (RealSense z16, LeRobotDataset's default output) or "m" (float frames)."""
    if depth_unit not in DEPTH_UNITS:
        raise ValueError(f"depth_unit: expected one of {sorted(DEPTH_UNITS)}, got {depth_unit!r}")
    return DEPTH_UNITS[depth_unit]


def as_depth_image(name: str, depth, intrinsics: PinholeIntrinsics) -> np.ndarray:
    """A (H, W) view of a depth frame given as (H, W), (H, W, 1) or (1, H, W) (numpy or torch)."""
    if hasattr(depth, "detach"):
        depth = depth.detach().cpu().numpy()
    depth = np.asarray(depth)
    expected = (intrinsics.height, intrinsics.width)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    elif depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.shape != expected:
        raise ValueError(
            f"{name}: expected a depth image of shape {expected} (or {expected + (1,)}, {(1,) + expected}) "
            f"matching the intrinsics, got {tuple(np.shape(depth))}"
        )
    if not (np.issubdtype(depth.dtype, np.integer) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"{name}: expected integer or floating depth values, got dtype {depth.dtype}")
    return depth


def auto_pixel_stride(intrinsics: PinholeIntrinsics, max_depth: float, voxel_size: float) -> int:
    """The largest pixel stride whose neighbouring samples, on a surface facing the camera at its farthest
    valid depth, are still at most one voxel apart: finer pixels only put more points into the same voxels."""
    return max(1, int(voxel_size * min(intrinsics.fx, intrinsics.fy) / max_depth))


class RayGrid:
    """Per-pixel ray directions of one camera, computed once: back-projection is then a few array passes.

    A pixel's world point is t + z (R[:, 0] x_u + R[:, 1] y_v + R[:, 2]) with x_u = (u - cx) / fx depending on
    the column only and y_v = (v - cy) / fy on the row only, so each world coordinate is an outer sum of a
    row and a column vector times the depth; no (H W, 3) ray array is multiplied by R per frame. The frame
    stays in its own unit (the scale is folded into the thresholds and the kept pixels' depths) and the
    per-pixel buffers are reused, so a frame costs no full-size conversion or allocation.
    """

    def __init__(self, intrinsics: PinholeIntrinsics, stride: int = 1):
        if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
            raise ValueError(f"pixel_stride: expected a positive int, got {stride!r}")
        self.intrinsics, self.stride = intrinsics, int(stride)
        # Every stride-th pixel of every stride-th row (RealSense's decimation filter keeps one in s x s too).
        self.x = ((np.arange(0, intrinsics.width, stride) - intrinsics.cx) / intrinsics.fx).astype(np.float32)
        self.y = ((np.arange(0, intrinsics.height, stride) - intrinsics.cy) / intrinsics.fy).astype(np.float32)
        pixels = len(self.x) * len(self.y)
        self._height = np.empty(pixels, dtype=np.float32)
        self._keep = np.empty(pixels, dtype=bool)
        self._test = np.empty(pixels, dtype=bool)
        # A fixed camera sees the plane at the same slope every frame: its per-pixel term is kept by pose.
        self._along_key: bytes | None = None
        self._along = np.empty(pixels, dtype=np.float32)

    def _plane_slope(self, h: np.ndarray, key: bytes) -> np.ndarray:
        if key != self._along_key:
            np.add(
                (float(h[1]) * self.y)[:, None],
                (float(h[0]) * self.x + float(h[2]))[None, :],
                out=self._along.reshape(len(self.y), len(self.x)),
            )
            self._along_key = key
        return self._along

    def world_points(
        self,
        depth: np.ndarray,
        scale: float,
        world_from_camera: np.ndarray,
        min_depth: float,
        max_depth: float,
        plane: tuple[np.ndarray, float, float] | None = None,
    ) -> np.ndarray:
        """(K, 3) float32 world points of the pixels with min_depth < z < max_depth (NaN and inf fail both),
        every `stride`-th pixel of every `stride`-th row.

        `depth` is the (H, W) frame in its own unit, `scale` metres per unit. `plane` = (unit normal n,
        offset b, margin): pixels whose world point has n . p - b <= margin are dropped before their 3-D
        coordinates are formed (the table is most of a typical frame).
        """
        rotation, translation = world_from_camera[:3, :3], world_from_camera[:3, 3]
        width = len(self.x)
        if self.stride > 1:
            depth = depth[:: self.stride, :: self.stride]
        depth = depth.reshape(-1)
        keep, test = self._keep, self._test
        np.greater(depth, np.float32(min_depth / scale), out=keep)
        np.less(depth, np.float32(max_depth / scale), out=test)
        keep &= test
        if plane is not None:
            # Height above the plane of each pixel's point, n . p - b = n . t - b + z (n R ray), in 2 passes.
            normal, offset, margin = plane
            h = (normal @ rotation) * scale
            along = self._plane_slope(h, h.tobytes())
            np.multiply(along, depth, out=self._height, casting="unsafe")
            np.greater(self._height, np.float32(margin + offset - float(normal @ translation)), out=test)
            keep &= test
        index = np.flatnonzero(keep)
        rows, cols = np.divmod(index, width)
        z = depth[index].astype(np.float32)
        if scale != 1.0:
            z *= np.float32(scale)
        x, y = self.x[cols] * z, self.y[rows] * z
        points = np.empty((len(z), 3), dtype=np.float32)
        for axis in range(3):
            r = rotation[axis].astype(np.float32)
            column = points[:, axis]
            np.multiply(x, r[0], out=column)
            column += r[1] * y
            column += r[2] * z
            column += np.float32(translation[axis])
        return points
