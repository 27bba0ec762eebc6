"""Spinning-LiDAR sensor models: how many rows a range image of each has, its vertical field of view, and a column
count. A model is used where a cloud carries no per-point ``ring``; ``--rows --cols --fov-up --fov-down`` give
the same for any other sensor.

The vertical angles are the datasheets' top and bottom **beam** elevations. A range image's rows are bins, so the
image's edges lie half a beam spacing beyond them (:meth:`SensorModel.grid`): with equally spaced beams, every
beam then falls on the centre of its own row, and no beam on a bin edge, where rounding would decide its row.
Where a sensor's beams are not equally spaced (the HDL-64E's upper and lower blocks), uniform rows are an
approximation: two beams may share a row and leave another empty. A cloud with a ``ring`` field avoids it.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SensorModel:
    name: str
    rows: int  # beams
    cols: int  # azimuth bins of one revolution
    top_deg: float  # elevation of the highest beam
    bottom_deg: float  # elevation of the lowest beam
    source: str  # where the numbers come from

    def grid(self) -> tuple[int, int, float, float]:
        """``(rows, cols, fov_up_deg, fov_down_deg)``: the image edges, half a beam spacing outside the beams."""
        half = (self.top_deg - self.bottom_deg) / (self.rows - 1) / 2
        return self.rows, self.cols, self.top_deg + half, self.bottom_deg - half


MODELS: dict[str, SensorModel] = {m.name: m for m in (
    # Velodyne HDL-64E S2 user's manual (63-HDL64ES2), Specifications: 64 lasers, vertical field of view +2° up to
    # -24.8° down, "64 equally spaced angular subdivisions (approximately 0.4°)"; the KITTI raw recordings use this
    # sensor (Geiger et al., IJRR 2013: 26.8° vertical field of view). 2048 columns: RangeNet++'s KITTI range image
    # (lidar-bonnetal, H = 64, W = 2048; its own fov_up 3° / fov_down -25° are wider than the beams).
    SensorModel("velodyne-hdl64e", 64, 2048, 2.0, -24.8,
                "Velodyne HDL-64E S2 user's manual: 64 lasers, +2° to -24.8° (~0.4° apart); RangeNet++ W = 2048"),
    # Velodyne VLP-16 user manual (63-9243), Specifications: 16 channels, vertical field of view 30° (+15° to
    # -15°), vertical angular resolution 2.0°, horizontal 0.1°-0.4° (0.2° at 600 rpm, 10 Hz: 1800 columns).
    SensorModel("velodyne-vlp16", 16, 1800, 15.0, -15.0,
                "Velodyne VLP-16 user manual: 16 channels, +15° to -15°, 2° apart; 0.2° at 10 Hz"),
    # Ouster OS1 datasheet (Gen 1): vertical field of view +16.6° to -16.6° (33.2°) for the 64- and 16-channel
    # sensors, +22.5° to -22.5° (45°) for the 128-channel one; horizontal resolution 512, 1024 or 2048
    # (configurable; 1024 is the drivers' default lidar_mode 1024x10). Later hardware revisions changed the field
    # of view (Rev 6: 45° for every OS1): Ouster clouds carry a ring field, which takes precedence.
    SensorModel("ouster-os1-64", 64, 1024, 16.6, -16.6,
                "Ouster OS1 datasheet (Gen 1): 64 beams, +16.6° to -16.6°; 512/1024/2048 columns"),
    SensorModel("ouster-os1-128", 128, 1024, 22.5, -22.5,
                "Ouster OS1 datasheet (Gen 1): 128 beams, +22.5° to -22.5°; 512/1024/2048 columns"),
    # Hesai PandarXT-32 user manual, Specifications: 32 channels, vertical field of view 31° (-16° to +15°),
    # vertical resolution 1°, horizontal resolution 0.18° at 10 Hz (2000 columns).
    SensorModel("hesai-xt32", 32, 2000, 15.0, -16.0,
                "Hesai PandarXT-32 user manual: 32 channels, +15° to -16°, 1° apart; 0.18° at 10 Hz"),
)}


def sensor_model(name: str) -> SensorModel:
    """The model named ``name`` (case-insensitive); ValueError listing the known ones otherwise."""
    m = MODELS.get(name.strip().lower())
    if m is None:
        raise ValueError(f"unknown LiDAR model {name!r}; known: {', '.join(MODELS)}")
    return m
