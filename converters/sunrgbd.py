"""``sunrgbd``: SUN RGB-D (Song et al. 2015), four sensors, bit-rotated uint16 millimetres.

Layout (``SUNRGBD.zip`` from the SUN RGB-D site)::

    ROOT/SUNRGBD/{kv1,kv2,realsense,xtion}/<collection>/<scene>/depth/<frame>.png       raw sensor depth
    ROOT/SUNRGBD/{kv1,kv2,realsense,xtion}/<collection>/<scene>/depth_bfx/<frame>.png   hole-filled depth
    ROOT/SUNRGBD/{kv1,kv2,realsense,xtion}/<collection>/<scene>/intrinsics.txt          3×3 K, row-major

Depth: uint16 rotated by 3 bits like SUN3D, ``d = (v >> 3) | (v << 13)`` (16-bit), metres = d / 1000, 0 = invalid.
``--depth-dir`` picks the folder (``depth`` = the sensor's own depth, the default; ``depth_bfx`` = filled by an
algorithm). ``--encoding mm`` reads re-packed copies that store plain millimetres **(U)** (e.g. ZoeDepth-style
``SUNRGBD/test/gt/*.png``; use ``--depth-dir gt``).

Range **(U)**: the SUN RGB-D toolbox (``read3dPoints.m``) clamps depth above 8 m to 8 m (some copies use 10 m).
Clamping invents geometry, so here depth beyond ``--max-depth`` (default 8 m, the toolbox's value) is *invalid*
instead; ``--max-depth 10`` keeps the longer range.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, option, register
from defm_data.convert.sources.common import Uint16PngConverter, find_part, read_matrix_intrinsics, rotate_right_3
from defm_data.format.sample import Intrinsics

SENSORS = {"kv1": "kinect-v1", "kv2": "kinect-v2", "realsense": "intel-realsense", "xtion": "asus-xtion"}


@dataclass
class SunRgbdOptions(ConverterOptions):
    encoding: str = option("rotated", "rotated (SUN RGB-D as published) or mm (plain-millimetre re-packs)",
                           choices=("rotated", "mm"))
    depth_dir: str = option("depth", "folder holding the depth PNGs: depth (raw), depth_bfx (filled), gt (re-packs)")
    max_depth: float = option(8.0, "depth beyond this many metres becomes invalid (toolbox: clamps at 8 m)")
    split: str = option("train", "split recorded in each sample")


@register
class SunRgbd(Uint16PngConverter):
    """SUN RGB-D: 10k indoor frames from Kinect v1/v2, RealSense and Xtion."""

    name = "sunrgbd"
    summary = "SUN RGB-D: uint16 mm rotated by 3 bits (or plain mm re-packs), >8 m invalid by default"
    layout = """ROOT/SUNRGBD/{kv1,kv2,realsense,xtion}/<collection>/<scene>/depth/<frame>.png  (rotated mm)
    .../<scene>/depth_bfx/ (filled; --depth-dir depth_bfx), .../<scene>/intrinsics.txt (3x3 K)"""
    Options = SunRgbdOptions
    options: SunRgbdOptions
    divisor = 1000.0

    def validate(self) -> None:
        o = self.options
        if not o.depth_dir or "/" in o.depth_dir or o.depth_dir in (".", ".."):
            raise ConversionError(f"sunrgbd: --depth-dir must be one folder name, got {o.depth_dir!r}")
        if not o.max_depth > 0:
            raise ConversionError(f"sunrgbd: --max-depth must be positive, got {o.max_depth}")

    def item_patterns(self) -> tuple[str, ...]:
        return (f"**/{self.options.depth_dir}/*.png",)

    def encoding_for(self, item: str) -> str:
        return ("uint16 png, mm rotated left by 3 bits" if self.options.encoding == "rotated"
                else "uint16 png, mm")

    def decode(self, raw: np.ndarray, item: str) -> np.ndarray:
        return rotate_right_3(raw) if self.options.encoding == "rotated" else raw

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parent.parent)

    def sensor_for(self, item: str) -> str:
        i = find_part(item, set(SENSORS))
        return SENSORS[Path(item).parts[i]] if i is not None else ""

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        f = self.base / Path(item).parent.parent / "intrinsics.txt"
        return self.optional_side(f, read_matrix_intrinsics)
