"""``habitat``: depth rendered with habitat-sim / habitat-lab (HM3D, Replica, Gibson, MP3D scenes).

Nothing canonical exists on disk: users render and save frames themselves. Layout (any nesting)::

    ROOT/**/*.npy   float32 metres (habitat-sim DEPTH sensor)      --encoding metres (default)
    ROOT/**/*.npy|.png  normalised [0, 1] (habitat-lab NORMALIZE_DEPTH: True, its default)  --encoding normalized

Normalised depth is ``d = n · (max − min) + min`` with the sensor's ``--min-depth`` / ``--max-depth`` (habitat-lab
defaults 0 and 10 m); 8/16-bit PNGs are read as ``n = value / 255`` or ``/ 65535``. habitat-lab clips to
[min, max] before normalising, so ``n = 0`` (no mesh, or nearer than min) is invalid, and ``n = 1`` (at or beyond
max) is invalid unless ``--keep-clipped-far``. In metres, 0 means no mesh. Pinhole sensors only (an
equirectangular sensor stores radial distance, which this converter refuses to mislabel): fx = fy =
``(W/2)/tan(hfov/2)`` from ``--hfov`` (habitat default 90°), principal point at the image centre.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from defm_data.convert.sources import raygeom
from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.curation import RENDERED_VIDEO_DEDUP
from defm_data.convert.sources.depthio import read_depth_file
from defm_data.format.sample import DepthSample, Intrinsics

SUFFIXES = (".npy", ".png", ".pfm", ".tif", ".tiff")


@dataclass
class HabitatOptions(ConverterOptions):
    encoding: str = option("metres", "metres (float32 m) or normalized ([0,1], needs the sensor's min/max)",
                           choices=("metres", "normalized"))
    min_depth: float = option(0.0, "the depth sensor's min_depth in metres (normalized encoding)")
    max_depth: float = option(10.0, "the depth sensor's max_depth in metres (normalized encoding; for metres, "
                                    "depth beyond it is invalid)")
    keep_clipped_far: bool = option(False, "normalized: keep n = 1 pixels as max_depth instead of invalid")
    hfov: float = option(90.0, "horizontal field of view of the sensor in degrees")
    glob: str = option("**/*", "which files to take (relative glob); .npy .png .pfm .tif(f) are used")
    sensor: str = option("habitat-depth", "sensor name recorded in each sample")
    split: str = option("train", "split recorded in each sample")


@register
class Habitat(Converter):
    """habitat-sim renders of HM3D / Replica / MP3D scenes (metres or habitat-lab's normalised depth)."""

    name = "habitat"
    kind = "synthetic"
    summary = "habitat-sim/lab renders (HM3D, Replica): float32 metres or normalised [0,1] with --min/--max-depth"
    layout = """ROOT/**/*.npy  float32 metres (--encoding metres), or
    ROOT/**/*.{npy,png}  normalised [0,1] (--encoding normalized --min-depth 0 --max-depth 10); --hfov 90"""
    Options = HabitatOptions
    # rendered video: drop frames where the camera did not move, and degenerate (constant) renders
    curation_defaults = {"dedup_threshold": RENDERED_VIDEO_DEDUP, "min_depth_spread": 0.01}
    options: HabitatOptions

    def validate(self) -> None:
        o = self.options
        if o.encoding not in ("metres", "normalized"):
            raise ConversionError(f"habitat: --encoding must be metres or normalized, got {o.encoding!r}")
        if not (0 <= o.min_depth < o.max_depth):
            raise ConversionError(f"habitat: need 0 <= --min-depth < --max-depth, got {o.min_depth}, {o.max_depth}")
        if not 0 < o.hfov < 180:
            raise ConversionError(f"habitat: --hfov must be in (0, 180) degrees, got {o.hfov}")

    def items(self) -> list[str]:
        return [p for p in self.rel_items(self.options.glob) if p.lower().endswith(SUFFIXES)]

    def _metres(self, raw: np.ndarray, item: str) -> tuple[np.ndarray, str]:
        o = self.options
        if o.encoding == "metres":
            if raw.dtype.kind != "f":
                raise SkipInput("needs_float", f"{item}: {raw.dtype} array but --encoding metres expects float metres")
            return raw.astype(np.float32), f"{raw.dtype}, metres"
        if raw.dtype == np.uint8 or raw.dtype == np.uint16:
            n = raw.astype(np.float64) / np.iinfo(raw.dtype).max
            enc = f"{raw.dtype} normalised /{np.iinfo(raw.dtype).max}"
        elif raw.dtype.kind == "f":
            n = raw.astype(np.float64)
            enc = f"{raw.dtype} normalised"
        else:
            raise SkipInput("bad_dtype", f"{item}: {raw.dtype} cannot hold normalised depth")
        with np.errstate(invalid="ignore"):
            if np.nanmax(n, initial=0.0) > 1.0 + 1e-6 or np.nanmin(n, initial=0.0) < 0.0:
                raise SkipInput("not_normalized", f"{item}: values outside [0, 1]; is it metres (--encoding metres)?")
            bad = ~np.isfinite(n) | (n <= 0.0)
            if not o.keep_clipped_far:
                bad |= n >= 1.0
        d = n * (o.max_depth - o.min_depth) + o.min_depth
        d[bad] = 0.0
        return d.astype(np.float32), f"{enc}, d = n*({o.max_depth}-{o.min_depth})+{o.min_depth} m"

    def read(self, item: str) -> Iterator[DepthSample]:
        o = self.options
        raw = read_depth_file(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.ndim != 2:
            raise SkipInput("not_2d", f"{item}: array of shape {raw.shape}")
        depth, enc = self._metres(raw, item)
        h, w = depth.shape
        f_px = raygeom.fx_from_fov(w, math.radians(o.hfov))
        yield DepthSample(origin={"path": item}, depth=depth, source_encoding=enc, sensor=o.sensor, split=o.split,
                          intrinsics=Intrinsics(f_px, f_px, (w - 1) / 2, (h - 1) / 2),
                          extra={"hfov_deg": o.hfov, "encoding": o.encoding},
                          max_depth=o.max_depth + 1e-6 if o.encoding == "normalized" else o.max_depth)
