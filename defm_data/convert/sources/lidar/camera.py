"""A point cloud projected into a pinhole camera: planar depth (z along the optical axis), closest point per pixel.

The camera is one 3×4 matrix ``M`` from LiDAR coordinates to the image: ``(u·w, v·w, w) = M · (x, y, z, 1)``, where
``w`` is the point's planar depth in the camera. For a camera with intrinsics K and extrinsics ``T`` (LiDAR →
camera optical frame: x right, y down, z forward) ``M = K · T[:3]``; for KITTI ``M = P_rect_0i · R_rect_00 ·
Tr_velo_to_cam`` (:mod:`.kitti_calib`), whose third row ``(0, 0, 1, t_z)`` makes ``w`` camera i's own z.

Pixel convention (that of :class:`~defm_data.format.sample.Intrinsics`): integer pixel indices are pixel centres,
so a point at ``(u, v)`` lands in column ``floor(u + 0.5)`` and row ``floor(v + 0.5)``, and back-projecting the
pixel with the recorded intrinsics gives the point's own ray to within half a pixel. Points with ``w <= 0``
(behind the camera) and points outside the image are dropped and counted; where several points fall on one
pixel the closest (smallest ``w``) is kept (:func:`~.closest.closest_per_cell`, independent of point order).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ....format.sample import Intrinsics
from .closest import closest_per_cell


@dataclass(frozen=True)
class CameraProjection:
    """Where a cloud goes: the image size, the LiDAR → image matrix and the intrinsics the record states."""

    width: int
    height: int
    matrix: np.ndarray  # (3, 4) float64
    intrinsics: Intrinsics

    def __post_init__(self) -> None:
        m = np.asarray(self.matrix, np.float64)
        if m.shape != (3, 4) or not np.isfinite(m).all():
            raise ValueError(f"camera matrix must be a finite 3x4 matrix, got {m.tolist() if m.size <= 16 else m.shape}")
        if abs(np.linalg.det(m[:, :3])) < 1e-12:
            raise ValueError(f"camera matrix is singular: {m.tolist()}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "matrix", m)

    @classmethod
    def pinhole(cls, intrinsics: Intrinsics, lidar_to_camera: np.ndarray, width: int, height: int) -> "CameraProjection":
        """A camera with intrinsics K whose optical frame is ``lidar_to_camera`` (4×4 or 3×4) from the LiDAR's."""
        k = np.array([[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]])
        t = np.asarray(lidar_to_camera, np.float64)[:3]
        return cls(int(width), int(height), k @ t, intrinsics)


def project_to_camera(points: np.ndarray, camera: CameraProjection) -> tuple[np.ndarray, dict[str, int]]:
    """``(depth, counts)``: the (H, W) float64 planar depth in metres (0 = no point) and how many points were
    ``nonfinite`` (NaN or infinite), ``zero`` ((0, 0, 0): "no return"), ``behind`` the camera, ``outside`` the
    image, and ``kept`` (on a pixel)."""
    m = camera.matrix
    q = points.astype(np.float64, copy=False) @ m[:, :3].T
    q += m[:, 3]
    n = int(points.shape[0])
    # (0, 0, 0) is a driver's "no return", not a point at the LiDAR's origin. It maps to exactly M's last column, so
    # only points with that w are looked at; they are set aside as NaN
    cand = np.flatnonzero(q[:, 2] == m[2, 3])
    zeros = cand[~points[cand].any(axis=1)] if cand.size else cand
    q[zeros, 2] = np.nan
    w = q[:, 2]  # NaN or inf for a point with a NaN or inf coordinate (the product takes every coordinate)
    finite = np.isfinite(w)
    front = finite & (w > 0)
    n_finite, n_front = int(np.count_nonzero(finite)), int(np.count_nonzero(front))
    q = q[front]
    w = q[:, 2]
    u = q[:, 0] / w
    v = q[:, 1] / w
    # bounded as floats before the cast (a point far off the axis has a huge u that an int cast would wrap), then
    # decided on the integer pixel itself
    near = (u > -1.0) & (u < camera.width) & (v > -1.0) & (v < camera.height)
    col = np.floor(u[near] + 0.5).astype(np.int64)
    row = np.floor(v[near] + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    col, row = col[inside], row[inside]
    depth = closest_per_cell(row * camera.width + col, w[near][inside], camera.width * camera.height)
    kept = int(col.size)
    counts = {"points": n, "nonfinite": n - n_finite - int(zeros.size), "zero": int(zeros.size),
              "behind": n_finite - n_front, "outside": n_front - kept, "kept": kept}
    return depth.reshape(camera.height, camera.width), counts
