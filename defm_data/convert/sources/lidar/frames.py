"""What the three LiDAR sources share: their options (``--projection``, the range-image grid) and the one step from a
cloud to a :class:`~defm_data.format.sample.DepthSample`.

Depth is stored as uint16 codes of 1/256 m (KITTI's ``velodyne_raw`` unit: 3.9 mm steps, bit-exact in the set)
up to ``--max-range`` (default 255 m); a larger ``--max-range`` takes the finest unit that still reaches it
(``floor(65535 / max_range)`` codes per metre). A camera frame is planar z with the camera's intrinsics; a range
image is range with its ``projection`` (FORMAT.md "Projection models").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...converter import ConversionError, ConverterOptions, option
from ....format.sample import DepthSample
from .camera import CameraProjection, project_to_camera
from .cloud import Cloud, CloudError
from .rangeimage import RangeGrid, range_image
from .sensors import MODELS, sensor_model

PROJECTIONS = ("camera", "range")
#: KITTI's unit: codes of 1/256 m
DIVISOR = 256.0


@dataclass
class LidarOptions(ConverterOptions):
    """The range-image grid and storage options every LiDAR source has (``--projection`` is each source's own)."""

    lidar_model: str | None = option(None, f"sensor model giving a range image's rows, columns and vertical field "
                                           f"of view: {', '.join(MODELS)}")
    rows: int | None = option(None, "range image rows (overrides the model's)")
    cols: int | None = option(None, "range image columns: azimuth bins over 360° (overrides the model's)")
    fov_up: float | None = option(None, "degrees: elevation of the range image's top edge (overrides the model's)")
    fov_down: float | None = option(None, "degrees: elevation of the range image's bottom edge, e.g. -25")
    ring: str = option("auto", "range image rows from the cloud's ring field where it has one (auto), or always "
                               "from the field of view (ignore)", choices=("auto", "ignore"))
    max_range: float = option(255.0, "metres: points farther away become invalid (up to 255 m stored in 1/256 m)")


def check_lidar_options(o: LidarOptions, name: str, projection: str | None) -> None:
    """Refuse impossible option combinations once, before any cloud is read."""
    if projection is not None and projection not in PROJECTIONS:
        raise ConversionError(f"{name}: --projection must be camera or range, got {projection!r}")
    if not (o.max_range > 0 and math.isfinite(o.max_range)) or o.max_range > 65535:
        raise ConversionError(f"{name}: --max-range must be in (0, 65535] metres, got {o.max_range}")
    if o.lidar_model:
        try:
            sensor_model(o.lidar_model)
        except ValueError as e:
            raise ConversionError(f"{name}: --lidar-model: {e}") from None
    if projection == "range":
        try:
            range_grid(o, ring=True)
        except ValueError as e:
            raise ConversionError(f"{name}: {e}") from None


def range_grid(o: LidarOptions, *, ring: bool) -> RangeGrid:
    """The grid from ``--lidar-model`` and the explicit flags (which override it). Without a field of view a grid
    is only possible for clouds with a ring field (``ring=True``), whose rows need none."""
    rows = cols = up = down = None
    if o.lidar_model:
        rows, cols, up, down = sensor_model(o.lidar_model).grid()
    rows = o.rows if o.rows is not None else rows
    cols = o.cols if o.cols is not None else cols
    up = o.fov_up if o.fov_up is not None else up
    down = o.fov_down if o.fov_down is not None else down
    if rows is None or cols is None:
        raise ValueError("a range image needs --lidar-model or --rows and --cols")
    if up is None or down is None:
        if not ring or o.ring == "ignore":
            raise ValueError("a range image of a cloud without a ring field needs a field of view: --lidar-model or "
                             "--fov-up and --fov-down")
        up, down = 90.0, -90.0  # stands in until the rings give the rows their elevations
    return RangeGrid(int(rows), int(cols), float(up), float(down))


def divisor_for(max_range: float) -> float:
    """Codes per metre: 256 up to 255 m, else the most that keep ``max_range`` within uint16."""
    return DIVISOR if max_range * DIVISOR <= 65535 else float(math.floor(65535 / max_range))


def _codes(metres: np.ndarray, max_range: float) -> tuple[np.ndarray, float]:
    divisor = divisor_for(max_range)
    m = np.where(metres <= max_range, metres, np.float32(0.0))
    return np.rint(m.astype(np.float64) * divisor).astype(np.uint16), divisor


def cloud_sample(cloud: Cloud, o: LidarOptions, projection: str, *, origin: dict[str, Any], sensor: str | None,
                 split: str, camera: CameraProjection | None = None, where: str = "cloud",
                 extra: dict[str, Any] | None = None) -> DepthSample:
    """The depth frame of one cloud: projected into ``camera`` (``projection="camera"``) or as a range image."""
    info: dict[str, Any] = {"projection": projection, "model": o.lidar_model}
    if projection == "camera":
        if camera is None:
            raise CloudError("no_camera", f"{where}: no camera to project into")
        metres, counts = project_to_camera(cloud.points, camera)
        fields: dict[str, Any] = dict(intrinsics=camera.intrinsics, depth_type="planar",
                                      source_encoding="LiDAR points projected into the camera: planar z")
    else:
        use_ring = cloud.ring if o.ring == "auto" else None
        try:
            grid = range_grid(o, ring=use_ring is not None)
        except ValueError as e:
            raise CloudError("no_field_of_view", f"{where}: {e}") from None
        metres, proj, counts = range_image(cloud.points, grid, use_ring)
        info["rows_from"] = "ring" if use_ring is not None else "field_of_view"
        fields = dict(intrinsics=None, depth_type="range", projection=proj,
                      source_encoding="LiDAR points as a spherical range image: range")
    info["points"] = counts
    codes, divisor = _codes(metres, o.max_range)
    fields["source_encoding"] += f", uint16 1/{divisor:g} m"
    return DepthSample(origin=origin, codes=codes, divisor=divisor, sensor=sensor, split=split,
                       extra={**(extra or {}), "lidar": info}, max_depth=o.max_range, **fields)
