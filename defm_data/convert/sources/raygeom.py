"""Ray distance ↔ planar depth, and per-pixel camera rays.

Some renderers store the **Euclidean distance from the optical centre** along each pixel's ray (Hypersim,
Taskonomy ``depth_euclidean``) rather than **planar depth** (z along the optical axis), which is what every set
written by this project holds. For a pixel whose ray direction is ``r`` (any length), ``z = dist · |r_z| / ‖r‖``.

Pixel convention (the one :class:`defm_data.format.sample.Intrinsics` uses): integer pixel indices ``(x, y)`` are pixel
*centres*, ``x`` grows to the right, ``y`` downwards, and a pinhole ray is ``((x − cx)/fx, (y − cy)/fy, 1)``. An
image whose principal point sits at its geometric centre therefore has ``cx = (W − 1)/2``, ``cy = (H − 1)/2``
(e.g. Hypersim's ``u = x + 0.5 − W/2`` offsets).

Everything is computed in float64 and returned as float32; NaN (no geometry) stays NaN, so callers mask after.

Hypersim's tilt-shift cameras are described per scene by ``M_cam_from_uv`` (ml-hypersim
``metadata_camera_parameters.csv``): it maps ``(u, v, 1)``, with ``u ∈ [−1, 1]`` left→right and ``v ∈ [−1, 1]``
bottom→top over the image's outer edges, to a ray in camera coordinates (x right, y up, camera looking down −z).
"""
from __future__ import annotations

import math

import numpy as np

from ...format.sample import Intrinsics


def _as_f64(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _check_2d(dist: np.ndarray) -> None:
    if dist.ndim != 2:
        raise ValueError(f"depth must be 2-D (H×W), got shape {dist.shape}")


def pinhole_rays(height: int, width: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(H, W, 3) float64 rays ``((x − cx)/fx, (y − cy)/fy, 1)`` of a pinhole camera (OpenCV axes, z forward)."""
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be positive, got fx={fx}, fy={fy}")
    x = (np.arange(width, dtype=np.float64) - cx) / fx
    y = (np.arange(height, dtype=np.float64) - cy) / fy
    rays = np.empty((height, width, 3), np.float64)
    rays[..., 0] = x[None, :]
    rays[..., 1] = y[:, None]
    rays[..., 2] = 1.0
    return rays


def planar_factor(rays: np.ndarray) -> np.ndarray:
    """(H, W) float64 ``|r_z| / ‖r‖``: planar depth = ray distance × this (cosine of the off-axis angle)."""
    r = _as_f64(rays)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"rays must be (H, W, 3), got shape {r.shape}")
    norm = np.sqrt((r * r).sum(axis=2))
    if not np.all(norm > 0):
        raise ValueError("rays must be non-zero")
    return np.abs(r[..., 2]) / norm


def planar_from_rays(dist: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Planar depth from ray distance with explicit per-pixel rays (H, W, 3): ``z = dist · |r_z| / ‖r‖``."""
    d = _as_f64(dist)
    _check_2d(d)
    if rays.shape[:2] != d.shape:
        raise ValueError(f"rays of shape {rays.shape} do not match depth of shape {d.shape}")
    return (d * planar_factor(rays)).astype(np.float32)


def ray_to_planar(dist: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Planar depth from ray distance for a pinhole camera: ``z = dist / sqrt(((x−cx)/fx)² + ((y−cy)/fy)² + 1)``."""
    d = _as_f64(dist)
    _check_2d(d)
    return planar_from_rays(d, pinhole_rays(d.shape[0], d.shape[1], fx, fy, cx, cy))


def planar_to_ray(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The inverse of :func:`ray_to_planar` (TartanAir's ``depth_to_dist``): ``dist = z · ‖r‖ / r_z``."""
    z = _as_f64(depth)
    _check_2d(z)
    return (z / planar_factor(pinhole_rays(z.shape[0], z.shape[1], fx, fy, cx, cy))).astype(np.float32)


def fx_from_fov(size_px: int, fov_rad: float) -> float:
    """Focal length in pixels for a field of view across ``size_px`` pixels (edge to edge): ``(size/2)/tan(fov/2)``."""
    if not 0 < fov_rad < math.pi:
        raise ValueError(f"field of view must be in (0, π) radians, got {fov_rad}")
    return (size_px / 2.0) / math.tan(fov_rad / 2.0)


# ---------------------------------------------------------------------------------------------------------
# Hypersim's uv → camera matrix

def uv_grid(height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 ``(u, v, 1)`` at pixel centres: ``u = −1 + (2x+1)/W``, ``v = 1 − (2y+1)/H`` (row 0 on top)."""
    u = -1.0 + (2.0 * np.arange(width, dtype=np.float64) + 1.0) / width
    v = 1.0 - (2.0 * np.arange(height, dtype=np.float64) + 1.0) / height
    g = np.empty((height, width, 3), np.float64)
    g[..., 0] = u[None, :]
    g[..., 1] = v[:, None]
    g[..., 2] = 1.0
    return g


def rays_from_cam_from_uv(m_cam_from_uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 camera-space rays ``M_cam_from_uv @ (u, v, 1)`` (Hypersim axes: looking down −z)."""
    m = _as_f64(m_cam_from_uv)
    if m.shape != (3, 3):
        raise ValueError(f"M_cam_from_uv must be 3×3, got shape {m.shape}")
    return uv_grid(height, width) @ m.T


def is_plain_pinhole(m_cam_from_uv: np.ndarray, *, tol: float = 1e-9) -> bool:
    """True when the matrix has no tilt or skew: only the diagonal and the shift column (02, 12) are non-zero."""
    m = _as_f64(m_cam_from_uv)
    scale = float(np.abs(m).max()) or 1.0
    return all(abs(m[i, j]) <= tol * scale for i, j in ((0, 1), (1, 0), (2, 0), (2, 1)))


def pinhole_from_cam_from_uv(m_cam_from_uv: np.ndarray, height: int, width: int, *,
                             force: bool = False) -> Intrinsics | None:
    """OpenCV-convention intrinsics of a plain-pinhole ``M_cam_from_uv`` (None for a tilted image plane).

    With ``M = [[a, 0, b], [0, c, d], [0, 0, −e]]``: camera x = a·u + b, y(up) = c·v + d, z = −e, so in OpenCV axes
    ``fx = e·W/(2a)``, ``cx = (1 − b/a)·W/2 − 0.5``, ``fy = e·H/(2c)``, ``cy = (1 + d/c)·H/2 − 0.5``.
    ``force=True`` returns this affine part even for a tilted plane (an approximation, to be labelled as such).
    """
    m = _as_f64(m_cam_from_uv)
    if not force and not is_plain_pinhole(m):
        return None
    a, b, c, d, e = m[0, 0], m[0, 2], m[1, 1], m[1, 2], -m[2, 2]
    if not (a > 0 and c > 0 and e > 0):
        raise ValueError(f"M_cam_from_uv is not a forward-looking camera: {m.tolist()}")
    return Intrinsics(fx=float(e * width / (2 * a)), fy=float(e * height / (2 * c)),
                      cx=float((1 - b / a) * width / 2 - 0.5), cy=float((1 + d / c) * height / 2 - 0.5))
