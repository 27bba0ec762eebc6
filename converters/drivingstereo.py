"""``drivingstereo``: DrivingStereo (Yang et al. 2019), LiDAR-derived depth and disparity for driving stereo.

Layout (the DrivingStereo downloads, unpacked into one root)::

    ROOT/train-depth-map/<seq>/<seq>_<time>.png                 uint16, metres = value / 256
    ROOT/train-disparity-map/<seq>/<seq>_<time>.png             uint16, pixels = value / 256 (U)
    ROOT/test-depth-map/depth-map-half-size/<seq>_<time>.png    (and test-disparity-map/...)
    ROOT/<weather>/depth-map-full-size/...                      sunny / cloudy / foggy / rainy subsets
    ROOT/calib/half-image-calib/<seq>.txt                       KITTI-style: S_rect_101, P_rect_101, T_103, ...

(any folder named ``depth_maps``/``disparity_maps`` or containing ``depth-map``/``disparity-map`` is taken;
``<seq>`` is the file name before its first ``_``). 0 = invalid in both kinds of map.

``--maps depth`` (default) stores the published depth bit-exactly (codes / 256). ``disparity`` converts disparity
to float metres, ``depth = bf / disparity`` with ``disparity = value / --disparity-divisor`` (256 by default
**(U)**: one third-party loader uses 128 for the full-size set). ``bf`` (pixels × metres) is ``--bf`` when given,
else fx × baseline from the sequence's calibration: fx = ``P_rect_101[0,0]`` rescaled to the map's width when the
calibration is for another size (``S_rect_101``), baseline = ‖``T_103``‖. The translation column of ``P_rect_103``
is not used: two independent users found it twice the physical baseline in the half-size calibration files.
Intrinsics are recorded from the same calibration when it is found.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import (SideFileError, Uint16PngConverter, calib_matrix, fit_intrinsics,
                                       intrinsics_from_matrix, read_calib_kv)
from defm_data.format.sample import DepthSample, Intrinsics

WEATHERS = ("sunny", "cloudy", "foggy", "rainy")


@dataclass
class DrivingStereoOptions(ConverterOptions):
    maps: str = option("depth", "depth (published depth maps, exact), disparity (-> depth via bf) or both",
                       choices=("depth", "disparity", "both"))
    disparity_divisor: float = option(256.0, "stored disparity units per pixel (U: 256; 128 reported for full size)")
    bf: float | None = option(None, "focal length x baseline in pixel*metres for disparity maps (default: calib)")
    calib_dir: str | None = option(None, "folder of <seq>.txt calibration files (default: ROOT/*calib*/**)",
                                   path=True)
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@dataclass(frozen=True)
class StereoCalib:
    width: int | None
    height: int | None
    intrinsics: Intrinsics
    baseline: float | None


def read_stereo_calib(path: Path) -> StereoCalib:
    kv = read_calib_kv(path)
    where = str(path)
    intr = intrinsics_from_matrix(calib_matrix(kv, "P_rect_101", (3, 4), where=where), where=where)
    size = kv.get("S_rect_101")
    w, h = (int(size[0]), int(size[1])) if size is not None and size.size == 2 else (None, None)
    t = kv.get("T_103")
    baseline = float(np.linalg.norm(t)) if t is not None and t.size == 3 else None
    if baseline is not None and not (math.isfinite(baseline) and baseline > 0):
        raise SideFileError(f"{path}: T_103 gives a baseline of {baseline}")
    return StereoCalib(w, h, intr, baseline)


def _map_kind(item: str) -> str | None:
    for part in Path(item).parts[:-1]:
        low = part.lower()
        if low == "depth_maps" or "depth-map" in low:
            return "depth"
        if low == "disparity_maps" or "disparity-map" in low:
            return "disparity"
    return None


@register
class DrivingStereo(Uint16PngConverter):
    """DrivingStereo: 180k stereo frames of Chinese roads, depth from multi-frame LiDAR."""

    name = "drivingstereo"
    summary = "DrivingStereo: depth maps uint16/256 (exact) or disparity -> bf/disparity with calibrated bf"
    layout = """ROOT/train-depth-map/<seq>/<seq>_<t>.png  uint16/256 m;  ROOT/train-disparity-map/... uint16/256 px
    ROOT/test-depth-map/depth-map-half-size/*.png;  ROOT/calib/half-image-calib/<seq>.txt (P_rect_101, T_103)"""
    Options = DrivingStereoOptions
    options: DrivingStereoOptions
    patterns = ("**/*.png",)
    divisor = 256.0
    source_encoding = "uint16 png, 1/256 m"
    sensor = "lidar-derived (multi-frame)"

    def validate(self) -> None:
        o = self.options
        if not o.disparity_divisor > 0:
            raise ConversionError("drivingstereo: --disparity-divisor must be positive")
        if o.bf is not None and not o.bf > 0:
            raise ConversionError("drivingstereo: --bf must be positive (pixels x metres)")
        if o.calib_dir and not Path(o.calib_dir).is_dir():
            raise ConversionError(f"drivingstereo: --calib-dir {o.calib_dir} is not a folder")

    def accept(self, item: str) -> bool:
        kind = _map_kind(item)
        return kind is not None and self.options.maps in (kind, "both")

    @staticmethod
    def _sequence(item: str) -> str:
        return Path(item).name.split("_", 1)[0]

    def sequence_of(self, item: str) -> str:
        return f"{Path(item).parts[0]}/{self._sequence(item)}"

    def split_for(self, item: str) -> str:
        top = Path(item).parts[0].lower()
        return "train" if top.startswith("train") else "test" if top.startswith("test") or top in WEATHERS else "train"

    def extra_for(self, item: str) -> dict[str, Any]:
        weather = next((p for p in Path(item).parts if p.lower() in WEATHERS), None)
        return {"sequence": self._sequence(item), **({"weather": weather.lower()} if weather else {})}

    def _calib_files(self) -> dict[str, list[Path]]:
        """sequence → its calibration files (half- and full-size ones may both exist)."""
        if self.options.calib_dir:
            dirs = [Path(self.options.calib_dir)]
        else:
            dirs = [d for d in sorted(self.base.iterdir()) if d.is_dir() and "calib" in d.name.lower()]

        def make() -> dict[str, list[Path]]:
            out: dict[str, list[Path]] = {}
            for d in dirs:
                for f in sorted(d.rglob("*.txt")):
                    out.setdefault(f.stem, []).append(f)
            return out
        return self.cached("calib_files", make, deps=(self.base, *dirs))

    def _calib(self, item: str, width: int) -> StereoCalib | None:
        files = self._calib_files().get(self._sequence(item), [])
        calibs = [self.required_side(f, read_stereo_calib, reason="bad_calibration", item=item) for f in files]
        if not calibs:
            return None
        return next((c for c in calibs if c.width == width), calibs[0])  # prefer the one made for this size

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        c = self._calib(item, shape[1])
        if c is None:
            return None
        return fit_intrinsics(c.intrinsics, (c.width, c.height) if c.width and c.height else None,
                              (shape[1], shape[0]))

    def read(self, item: str) -> Iterator[DepthSample]:
        if _map_kind(item) != "disparity":
            yield from super().read(item)
            return
        o = self.options
        codes = self.read_uint16(item)
        h, w = codes.shape
        intr = self.intrinsics_for(item, (h, w))
        if o.bf is not None:
            bf, bf_from = float(o.bf), "--bf"
        else:
            c = self._calib(item, w)
            if c is None or c.baseline is None or intr is None:
                raise SkipInput("missing_calibration", f"{item}: no calibration with P_rect_101 and T_103 for "
                                                       f"sequence {self._sequence(item)}; pass --bf")
            bf, bf_from = intr.fx * c.baseline, "calibration fx x |T_103|"
        disp = codes.astype(np.float64) / o.disparity_divisor
        with np.errstate(divide="ignore"):
            depth = np.where(codes > 0, bf / disp, 0.0)
        yield DepthSample(origin={"path": item}, depth=depth.astype(np.float32),
                          source_encoding=f"uint16 png disparity, 1/{o.disparity_divisor:g} px; depth = bf / disparity",
                          sensor=self.sensor, split=self.split_for(item), intrinsics=intr,
                          extra={**self.extra_for(item), "bf": bf, "bf_from": bf_from}, max_depth=o.max_depth)
