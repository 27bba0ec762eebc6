"""How a frame's pixels map to rays: a pinhole camera (the record's ``intrinsics``) or a spherical range image (the
record's ``projection``), as FORMAT.md "Projection models" defines them.

* A record without ``projection`` is a pinhole frame (every set written before range images existed): planar depth
  ``z``, and, when ``intrinsics`` is not null, pixel ``(x, y)`` is the ray ``((x − cx)/fx, (y − cy)/fy, 1)``.
* ``"projection": {"model": "spherical", ...}`` is a range image: the value is the range ``‖p‖`` (``depth_type``
  ``"range"``), row ``r`` is an elevation, column ``c`` an azimuth, in the sensor frame (x forward, y left, z up).

:func:`pinhole_intrinsics` is what a consumer that back-projects with intrinsics calls: it refuses a range image
with :class:`NotPinholeError` saying what it is, instead of treating it as a camera without calibration.
:func:`points_from_depth` back-projects either kind.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

SPHERICAL = "spherical"


class ProjectionError(ValueError):
    """A ``projection`` object that breaks FORMAT.md's rules (the message names the field)."""


class NotPinholeError(ValueError):
    """A frame that is not a pinhole camera image (a LiDAR range image), given to a consumer that needs one."""


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_projection(proj: Any, height: int, width: int) -> None:
    """Raise :class:`ProjectionError` unless ``proj`` is a valid spherical projection of a height × width image."""
    if not isinstance(proj, dict):
        raise ProjectionError(f"projection: {str(proj)[:40]!r} is not an object")
    if proj.get("model") != SPHERICAL:
        raise ProjectionError(f"projection.model: {str(proj.get('model'))[:40]!r} is not {SPHERICAL!r}")
    for field, size in (("rows", height), ("cols", width)):
        v = proj.get(field)
        if not (isinstance(v, int) and not isinstance(v, bool) and v == size):
            raise ProjectionError(f"projection.{field}: {str(v)[:40]!r} is not the image's "
                                  f"{'height' if field == 'rows' else 'width'} {size}")
    up, down, start = proj.get("fov_up_deg"), proj.get("fov_down_deg"), proj.get("azimuth_start_deg")
    if not (_finite(up) and _finite(down) and -90.0 <= down < up <= 90.0):
        raise ProjectionError(f"projection.fov_up_deg / fov_down_deg: {str(up)[:20]}, {str(down)[:20]} are not "
                              "finite with -90 <= fov_down_deg < fov_up_deg <= 90")
    if not _finite(start):
        raise ProjectionError(f"projection.azimuth_start_deg: {str(start)[:40]!r} is not a finite number")
    rows = proj.get("row_elevation_deg")
    if rows is not None:
        if not (isinstance(rows, list) and len(rows) == height):
            raise ProjectionError(f"projection.row_elevation_deg: not null and not a list of {height} entries")
        for e in rows:
            if not (e is None or (_finite(e) and -90.0 <= e <= 90.0)):
                raise ProjectionError(f"projection.row_elevation_deg: {str(e)[:40]!r} is neither null nor an "
                                      "angle in [-90, 90]")


def is_range_image(meta: Mapping[str, Any]) -> bool:
    """True for a record whose frame is a spherical range image."""
    proj = meta.get("projection")
    return isinstance(proj, dict) and proj.get("model") == SPHERICAL


def describe(meta: Mapping[str, Any]) -> str:
    """``pinhole`` / ``pinhole (no intrinsics)`` / ``range image 64x2048, +3.0° to -25.0°``, for messages."""
    if is_range_image(meta):
        p = meta["projection"]
        return f"range image {p['rows']}x{p['cols']}, {p['fov_up_deg']:+.1f}° to {p['fov_down_deg']:+.1f}°"
    return "pinhole" if meta.get("intrinsics") else "pinhole (no intrinsics)"


def pinhole_intrinsics(meta: Mapping[str, Any], *, where: str = "") -> dict[str, float] | None:
    """The record's pinhole intrinsics (None when it has none); :class:`NotPinholeError` for a range image, whose
    pixels are azimuth and elevation, not a pinhole camera's (use :func:`points_from_depth`)."""
    if is_range_image(meta):
        name = where or str(meta.get("key", "this frame"))
        raise NotPinholeError(f"{name}: a LiDAR range image ({describe(meta)}; its values are range, not planar z) "
                              "is not a pinhole camera frame; back-project it with "
                              "defm_data.format.projection.points_from_depth")
    return meta.get("intrinsics")


def spherical_rays(proj: Mapping[str, Any]) -> np.ndarray:
    """(rows, cols, 3) float64 unit rays of a spherical projection's pixel centres (NaN in rows without an
    elevation)."""
    rows, cols = int(proj["rows"]), int(proj["cols"])
    up, down = float(proj["fov_up_deg"]), float(proj["fov_down_deg"])
    elev = proj.get("row_elevation_deg")
    if elev is None:
        e = np.radians(up - (np.arange(rows) + 0.5) * (up - down) / rows)
    else:
        e = np.radians(np.array([np.nan if v is None else v for v in elev], np.float64))
    a = np.radians(float(proj["azimuth_start_deg"]) - (np.arange(cols) + 0.5) * 360.0 / cols)
    out = np.empty((rows, cols, 3), np.float64)
    out[..., 0] = np.cos(e)[:, None] * np.cos(a)[None, :]
    out[..., 1] = np.cos(e)[:, None] * np.sin(a)[None, :]
    out[..., 2] = np.sin(e)[:, None]
    return out


def points_from_depth(depth: np.ndarray, meta: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(points, pixels)``: the (N, 3) float64 points of a frame's valid pixels, in the camera's optical frame
    (pinhole) or the sensor frame (range image), and their (N, 2) ``(row, col)`` indices. A pinhole frame without
    intrinsics cannot be back-projected (ValueError)."""
    rows, cols = np.nonzero(depth > 0)
    d = depth[rows, cols].astype(np.float64)
    pixels = np.stack([rows, cols], axis=1)
    if is_range_image(meta):
        return spherical_rays(meta["projection"])[rows, cols] * d[:, None], pixels
    intr = meta.get("intrinsics")
    if not intr:
        raise ValueError(f"{meta.get('key', 'frame')}: no intrinsics; a pinhole frame needs them to be back-projected")
    x = (cols - intr["cx"]) / intr["fx"] * d
    y = (rows - intr["cy"]) / intr["fy"] * d
    return np.stack([x, y, d], axis=1), pixels
