"""KITTI raw calibration → the LiDAR → image matrix of one rectified camera, the dev kit's way.

``ROOT/<date>/calib_velo_to_cam.txt`` holds ``R`` (9) and ``T`` (3): Velodyne → camera 0 (unrectified).
``ROOT/<date>/calib_cam_to_cam.txt`` holds ``R_rect_00`` (9: camera 0 → rectified camera 0), ``P_rect_0i`` (12:
rectified camera 0 → image of camera i) and ``S_rect_0i`` (2: that image's width and height). The dev kit's
readme: ``y = P_rect_0i · R_rect_00 · Tr_velo_to_cam · x`` for a Velodyne point x (homogeneous, R_rect_00 and Tr
padded to 4×4). ``P_rect_0i``'s third row is ``(0, 0, 1, t_z)``, so y's third coordinate is the point's planar
depth in camera i, and its ``fx, fy, cx, cy`` are camera i's intrinsics.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ....format.sample import Intrinsics
from ..common import SideFileError, calib_matrix, intrinsics_from_matrix, read_calib_kv
from .camera import CameraProjection
from .extrinsics import ExtrinsicsError, check_rigid

CAMERAS = ("image_00", "image_01", "image_02", "image_03")


def velo_to_cam(path: Path) -> np.ndarray:
    """``Tr_velo_to_cam`` (4×4, checked rigid) from ``calib_velo_to_cam.txt``."""
    calib = read_calib_kv(path)
    r = calib_matrix(calib, "R", (3, 3), where=str(path))
    t = calib_matrix(calib, "T", (3, 1), where=str(path))
    try:
        return check_rigid(np.hstack([r, t]), str(path))
    except ExtrinsicsError as e:
        raise SideFileError(str(e)) from None


def kitti_camera(velo_to_cam_file: Path, cam_to_cam_file: Path, camera: str) -> CameraProjection:
    """The projection of Velodyne points into ``camera`` (``image_02`` ...) of one recording day."""
    if camera not in CAMERAS:
        raise SideFileError(f"camera {camera!r} is not one of {', '.join(CAMERAS)}")
    i = camera[-2:]
    tr = velo_to_cam(velo_to_cam_file)
    calib = read_calib_kv(cam_to_cam_file)
    where = str(cam_to_cam_file)
    r_rect = np.eye(4)
    r_rect[:3, :3] = calib_matrix(calib, "R_rect_00", (3, 3), where=where)
    try:
        check_rigid(r_rect, f"{where}: R_rect_00")
    except ExtrinsicsError as e:
        raise SideFileError(str(e)) from None
    p_rect = calib_matrix(calib, f"P_rect_{i}", (3, 4), where=where)
    intr: Intrinsics = intrinsics_from_matrix(p_rect, where=f"{where}: P_rect_{i}")
    if not np.allclose(p_rect[2, :3], [0.0, 0.0, 1.0]):
        raise SideFileError(f"{where}: P_rect_{i}'s third row {p_rect[2].tolist()} is not (0, 0, 1, t)")
    size = calib.get(f"S_rect_{i}")
    if size is None or size.size != 2 or not (size >= 1).all():
        raise SideFileError(f"{where}: no usable S_rect_{i} (the rectified image size)")
    width, height = int(round(size[0])), int(round(size[1]))
    try:
        return CameraProjection(width, height, p_rect @ r_rect @ tr, intr)
    except ValueError as e:
        raise SideFileError(f"{where}: {e}") from None
