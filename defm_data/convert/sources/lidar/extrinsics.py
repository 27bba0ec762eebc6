"""Rigid transforms from the LiDAR to a camera, checked before a single point is projected.

A transform is a 4×4 matrix ``T`` with ``p_camera = T · p_lidar`` (homogeneous), the camera frame being its optical
frame (x right, y down, z forward; REP 103's ``*_optical_frame``). It is accepted only if every entry is finite, the
last row is ``(0, 0, 0, 1)`` and its rotation is a rotation (``RᵀR = I`` and ``det R = +1`` to 1e-4, which the
7-digit matrices of KITTI's calibration files meet): a NaN or a scaled matrix is a one-line error, not a frame of
silently wrong depth.

Sources: a matrix (16 or 12 numbers, row-major), a rotation matrix or a quaternion ``(x, y, z, w)`` with a
translation (``geometry_msgs/Transform``), or a calibration YAML (:func:`read_calibration`). A
:class:`TransformTree` chains ``/tf_static`` transforms (parent → child) to get the LiDAR → camera transform between
any two frames of one tree.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ....format.sample import Intrinsics
from ..common import SideFileError, camera_info_intrinsics, read_mapping_file


class ExtrinsicsError(ValueError):
    """A transform or calibration that cannot be used; the message names where it came from and why."""


def check_rigid(m: Any, where: str) -> np.ndarray:
    """``m`` (4×4, 3×4, 16 or 12 numbers) as a checked 4×4 float64 rigid transform."""
    try:
        a = np.asarray(m, np.float64)
    except (TypeError, ValueError) as e:
        raise ExtrinsicsError(f"{where}: not a matrix of numbers ({e})") from None
    if a.size in (12, 16) and a.ndim == 1:
        a = a.reshape(-1, 4)
    if a.shape == (3, 4):
        a = np.vstack([a, [0.0, 0.0, 0.0, 1.0]])
    if a.shape != (4, 4):
        raise ExtrinsicsError(f"{where}: a transform is 4x4 or 3x4 (16 or 12 numbers), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ExtrinsicsError(f"{where}: the transform holds NaN or infinity: {a.tolist()}")
    if not np.allclose(a[3], [0.0, 0.0, 0.0, 1.0]):
        raise ExtrinsicsError(f"{where}: the last row is {a[3].tolist()}, not (0, 0, 0, 1)")
    r = a[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > 1e-4 or not np.linalg.det(r) > 0:
        raise ExtrinsicsError(f"{where}: the rotation part is not a rotation (|RᵀR − I| = {err:.2g}, det "
                              f"{np.linalg.det(r):.4g})")
    return a


def from_quaternion(q: Any, t: Any, where: str) -> np.ndarray:
    """The transform of a unit quaternion ``(x, y, z, w)`` and a translation; a quaternion whose norm is not 1
    (to 1e-3) is refused rather than normalised: it means the fields are not what they claim."""
    try:
        x, y, z, w = (float(v) for v in q)
        tx, ty, tz = (float(v) for v in t)
    except (TypeError, ValueError) as e:
        raise ExtrinsicsError(f"{where}: a quaternion is 4 numbers (x, y, z, w) and a translation 3 ({e})") from None
    values = (x, y, z, w, tx, ty, tz)
    if not all(math.isfinite(v) for v in values):
        raise ExtrinsicsError(f"{where}: NaN or infinity in the transform {values}")
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if abs(norm - 1.0) > 1e-3:
        raise ExtrinsicsError(f"{where}: the quaternion {(x, y, z, w)} has norm {norm:.6g}, not 1")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = r, (tx, ty, tz)
    return out


def invert(t: np.ndarray) -> np.ndarray:
    """The inverse of a rigid transform (exact form: ``(Rᵀ, −Rᵀ t)``)."""
    out = np.eye(4)
    r = t[:3, :3].T
    out[:3, :3], out[:3, 3] = r, -r @ t[:3, 3]
    return out


class TransformTree:
    """Static transforms (``/tf_static``): ``add(parent, child, T_parent_child)`` with ``p_parent = T · p_child``."""

    def __init__(self) -> None:
        self._parent: dict[str, tuple[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._parent)

    def add(self, parent: str, child: str, t: np.ndarray) -> None:
        self._parent[child.lstrip("/")] = (parent.lstrip("/"), t)  # the latest transform of a child wins

    def _to_root(self, frame: str) -> tuple[str, np.ndarray]:
        """(root, T_root_frame)."""
        t = np.eye(4)
        seen = set()
        f = frame.lstrip("/")
        while f in self._parent:
            if f in seen:
                raise ExtrinsicsError(f"/tf_static: the transforms form a loop through {f!r}")
            seen.add(f)
            parent, tp = self._parent[f]
            t = tp @ t
            f = parent
        return f, t

    def lookup(self, target: str, source: str) -> np.ndarray | None:
        """``T_target_source`` (``p_target = T · p_source``), or None when the two frames are not connected."""
        root_t, t_root_target = self._to_root(target)
        root_s, t_root_source = self._to_root(source)
        if root_t != root_s:
            return None
        return invert(t_root_target) @ t_root_source


@dataclass(frozen=True)
class Calibration:
    """What a calibration YAML gives: the LiDAR → camera transform and the camera (either may be absent)."""

    lidar_to_camera: np.ndarray | None
    intrinsics: Intrinsics | None
    width: int | None
    height: int | None


def read_calibration(path: str | Path) -> Calibration:
    """A calibration YAML (``yaml.safe_load``)::

        lidar_to_camera:          # p_camera = T · p_lidar, camera optical frame (x right, y down, z forward)
          matrix: [16 numbers]    # or 12 (3x4), row-major; or:
          rotation: [9 numbers]   # or quaternion: [x, y, z, w]
          translation: [x, y, z]
        camera: {width: 1242, height: 375, fx: .., fy: .., cx: .., cy: ..}   # or K: [9 numbers]

    ``camera_to_lidar`` (the inverse) is read as well, for tools that write the other direction.
    """
    p = Path(path)
    try:
        data = read_mapping_file(p)
    except SideFileError as e:
        raise ExtrinsicsError(str(e)) from None
    if not isinstance(data, dict):
        raise ExtrinsicsError(f"{p}: expected a mapping with lidar_to_camera and camera")
    known = {"lidar_to_camera", "camera_to_lidar", "camera"}
    unknown = set(data) - known
    if unknown:
        raise ExtrinsicsError(f"{p}: unknown keys {sorted(unknown)} (known: {sorted(known)})")
    if "lidar_to_camera" in data and "camera_to_lidar" in data:
        raise ExtrinsicsError(f"{p}: give lidar_to_camera or camera_to_lidar, not both")
    t = None
    for key in ("lidar_to_camera", "camera_to_lidar"):
        if key in data:
            t = _transform(data[key], f"{p}: {key}")
            if key == "camera_to_lidar":
                t = invert(t)
    intr = width = height = None
    if data.get("camera") is not None:
        try:
            width, height, intr = camera_info_intrinsics(data["camera"], where=f"{p}: camera")
        except SideFileError as e:
            raise ExtrinsicsError(str(e)) from None
        if width is not None and height is not None and (width < 1 or height < 1):
            raise ExtrinsicsError(f"{p}: camera size {width}x{height}")
    return Calibration(t, intr, width, height)


def _transform(spec: Any, where: str) -> np.ndarray:
    if not isinstance(spec, dict):
        raise ExtrinsicsError(f"{where}: expected a mapping with matrix, or rotation/quaternion and translation")
    if "matrix" in spec:
        return check_rigid(spec["matrix"], where)
    if "translation" not in spec:
        raise ExtrinsicsError(f"{where}: no matrix and no translation")
    if "quaternion" in spec:
        return check_rigid(from_quaternion(spec["quaternion"], spec["translation"], where), where)
    if "rotation" in spec:
        try:
            r = np.asarray(spec["rotation"], np.float64).reshape(3, 3)
            t = np.asarray(spec["translation"], np.float64).reshape(3)
        except (TypeError, ValueError) as e:
            raise ExtrinsicsError(f"{where}: rotation is 9 numbers, translation 3 ({e})") from None
        return check_rigid(np.hstack([r, t[:, None]]), where)
    raise ExtrinsicsError(f"{where}: no matrix, rotation or quaternion")
