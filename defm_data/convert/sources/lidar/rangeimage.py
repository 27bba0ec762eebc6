"""A point cloud as a spherical range image: range = ‖p‖ binned by azimuth and elevation, closest point per cell.

The sensor frame is the LiDAR's own: x forward, y left, z up (REP 103). For a point p:

* azimuth ``a = atan2(y, x)``; column ``floor((π − a) · cols / 2π)`` (mod ``cols``): column 0 starts at 180°
  (behind the sensor), azimuth decreases to the right, straight ahead is the middle of the image. This is
  RangeNet++'s ``proj_x`` with ``yaw = −atan2(y, x)``, so images line up with those of LiDAR models;
* elevation ``e = atan2(z, ‖(x, y)‖)``; row ``floor((fov_up − e) · rows / (fov_up − fov_down))``: row 0 at the top.
  A point outside ``fov_down < e ≤ fov_up`` is dropped and counted (RangeNet++ clamps such points onto the edge
  rows, where they overwrite real returns);
* or, where the cloud has a per-point ``ring``, the row is the ring: ring 0 at the top when the rings' elevations
  fall as the ring grows (Ouster), at the bottom when they rise (Velodyne, Hesai), decided from the cloud itself.
  Each row's elevation is recorded (the mean of its points' elevations in every 16th column, in whole
  micro-degrees summed exactly, so the same whatever the point order);
* the value is the range ``‖p‖`` in metres (not planar z), the smallest where several points share a cell.

The record's ``projection`` (FORMAT.md) carries rows, columns, field of view and, for ring rows, each row's
elevation, so any reader can turn a pixel back into its ray.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...limits import max_pixels
from .closest import closest_per_cell

#: the left edge of column 0, in degrees of azimuth (FORMAT.md ``azimuth_start_deg``)
AZIMUTH_START_DEG = 180.0


@dataclass(frozen=True)
class RangeGrid:
    """The range image's shape and vertical field of view (the image's edges, in degrees)."""

    rows: int
    cols: int
    fov_up_deg: float
    fov_down_deg: float

    def __post_init__(self) -> None:
        if not (isinstance(self.rows, int) and isinstance(self.cols, int) and self.rows >= 1 and self.cols >= 1):
            raise ValueError(f"range image rows and cols must be positive integers, got {self.rows} x {self.cols}")
        if self.rows * self.cols > max_pixels():
            raise ValueError(f"a {self.rows} x {self.cols} range image is above the pixel limit ({max_pixels():,})")
        up, down = self.fov_up_deg, self.fov_down_deg
        if not (math.isfinite(up) and math.isfinite(down) and -90.0 <= down < up <= 90.0):
            raise ValueError(f"field of view must satisfy -90 <= fov_down < fov_up <= 90 degrees, got up {up}, "
                             f"down {down}")


def azimuth(x: np.ndarray, y: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """``atan2(y, x)`` in [−π, π] from the half-angle identity ``tan(a/2) = y / (ρ + x) = (ρ − x) / y`` (ρ the
    distance from the z axis), each form where it has no cancellation: one ``arctan``, a fifth of numpy's
    ``arctan2`` time in float32, within a few ulp of it. NaN where ρ = 0."""
    with np.errstate(invalid="ignore", divide="ignore"):  # y = ±0 behind the sensor: ±inf, whose arctan is ±π/2
        return 2.0 * np.arctan(np.where(x >= 0, y / (flat + x), (flat - x) / y))


def range_image(points: np.ndarray, grid: RangeGrid, ring: np.ndarray | None = None
                ) -> tuple[np.ndarray, dict[str, Any], dict[str, int]]:
    """``(image, projection, counts)``: the (rows, cols) range image in metres (0 = no point; float64 for float64
    points, else float32), the record's ``projection`` object, and how many points were ``nonfinite`` (NaN or
    infinite), ``zero`` ((0, 0, 0): "no return"), ``outside_fov`` (uniform rows) or ``ring_outside`` (a ring ≥
    rows), and ``kept``."""
    work = np.float64 if points.dtype == np.float64 else np.float32
    x, y, z = (points[:, i].astype(work, copy=False) for i in range(3))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        flat = np.sqrt(x * x + y * y)
        rng = np.sqrt(flat * flat + z * z)  # NaN or inf for a NaN or inf coordinate, 0 for (0, 0, 0)
        elevation = np.arctan(z / flat)  # ±π/2 straight up or down
        col = np.floor((math.pi - azimuth(x, y, flat)) * (grid.cols / (2 * math.pi))).astype(np.int64)
    # azimuth −180° reaches cols (it is column 0); a NaN azimuth (straight up or down, or a NaN point) casts below 0
    col[(col < 0) | (col >= grid.cols)] = 0
    finite = rng < np.inf  # NaN compares false
    usable = finite & (rng > 0)
    n_finite, n_usable = int(np.count_nonzero(finite)), int(np.count_nonzero(usable))
    counts = {"points": int(points.shape[0]), "nonfinite": int(points.shape[0] - n_finite),
              "zero": n_finite - n_usable}
    row_elevation: list[float | None] | None = None
    up, down = grid.fov_up_deg, grid.fov_down_deg
    if ring is None:
        t = (math.radians(up) - elevation) * (grid.rows / math.radians(up - down))
        inside = usable & (t >= 0) & (t < grid.rows)
        row = t[inside].astype(np.int64)  # t >= 0: truncation is the floor
        counts["outside_fov"] = n_usable - int(row.size)
    else:
        inside = usable & (ring >= 0) & (ring < grid.rows)
        row, row_elevation = _ring_rows(ring[inside], elevation[inside], col[inside], grid.rows)
        counts["ring_outside"] = n_usable - int(row.size)
        known = [e for e in row_elevation if e is not None]
        if known:  # the image's edges: half a row spacing beyond the outermost rows
            half = (max(known) - min(known)) / (2 * max(len(known) - 1, 1)) if len(known) > 1 else 0.5
            up, down = min(90.0, max(known) + half), max(-90.0, min(known) - half)
    image = closest_per_cell(row * grid.cols + col[inside], rng[inside], grid.rows * grid.cols)
    counts["kept"] = int(row.size)
    projection = {"model": "spherical", "rows": grid.rows, "cols": grid.cols, "fov_up_deg": float(up),
                  "fov_down_deg": float(down), "azimuth_start_deg": AZIMUTH_START_DEG,
                  "row_elevation_deg": row_elevation}
    return image.reshape(grid.rows, grid.cols), projection, counts


#: a ring's elevation is averaged in whole micro-degrees: float64 sums of integers below 2**53 are exact in any
#: order, so the recorded elevations do not depend on the order of the points
_MICRO = 1e6
#: ... over the points in every 16th column (a pass over a sixteenth of the points, not a weighted count of all)
_EVERY = 16


def _ring_rows(rings: np.ndarray, elevation: np.ndarray, cols: np.ndarray, rows: int
               ) -> tuple[np.ndarray, list[float | None]]:
    """Rows from rings (top row = highest beam) and each row's elevation in degrees (None for an empty row): the
    mean of its points' elevations in every 16th column (in all its columns where those hold none of its points),
    rounded to a micro-degree. Which points are averaged depends on where they are, never on their order."""
    counts = np.bincount(rings, minlength=rows)[:rows]
    some = (cols & (_EVERY - 1)) == 0  # columns are >= 0 and _EVERY a power of two
    n_some = np.bincount(rings[some], minlength=rows)[:rows]
    if ((counts > 0) & (n_some == 0)).any():  # a sparse ring: average all points
        some, n_some = np.ones(rings.shape, bool), counts
    micro = np.multiply(elevation[some], 180.0 * _MICRO / math.pi, dtype=np.float64)
    np.rint(micro, out=micro)
    sums = np.bincount(rings[some], weights=micro, minlength=rows)[:rows]
    present = np.flatnonzero(counts)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.rint(sums / n_some) / _MICRO
    # rings numbered top to bottom (elevation falling as the ring grows) map straight to rows
    top_first = present.size > 1 and mean[present[0]] > mean[present[-1]]
    row = rings if top_first else rows - 1 - rings
    order = range(rows) if top_first else range(rows - 1, -1, -1)
    elev = [float(mean[r]) if counts[r] else None for r in order]
    return row.astype(np.int64, copy=False), elev
