"""``arkitscenes``: Apple ARKitScenes (Baruch et al. 2021): iPad LiDAR depth and Faro laser-scan depth, uint16 mm.

Layout (``raw`` downloads of ARKitScenes' ``download_data.py``)::

    ROOT/raw/{Training,Validation}/<video_id>/lowres_depth/<video_id>_<timestamp>.png     256×192, ARKit LiDAR
    ROOT/raw/{Training,Validation}/<video_id>/confidence/<video_id>_<timestamp>.png       uint8 0 low, 1 mid, 2 high
    ROOT/raw/{Training,Validation}/<video_id>/lowres_wide_intrinsics/<video_id>_<timestamp>.pincam
    ROOT/raw/{Training,Validation}/<video_id>/highres_depth/<video_id>_<timestamp>.png    1920×1440, from the Faro scan
    ROOT/raw/{Training,Validation}/<video_id>/wide_intrinsics/<video_id>_<timestamp>.pincam

Depth: uint16 millimetres, 0 = invalid (ARKitScenes' ``ValidDepthMask`` is ``depth != 0``), planar. ``.pincam`` =
``w h fx fy cx cy``; lowres depth pairs with ``lowres_wide_intrinsics``, highres with ``wide_intrinsics``: the same
file name, else the nearest timestamp within ``--intrinsics-tolerance`` seconds (the two stamps may differ by a
rounding step); none found → no intrinsics. A pincam of another size than the depth map is rescaled.

Confidence: ``--min-confidence`` (0, 1, 2) invalidates lowres pixels whose ARKit confidence is lower. The
default 0 keeps every non-zero pixel, as the publisher's own ``ValidDepthMask`` does and as ARKit delivers the
depth: low-confidence pixels are the sensor's real behaviour at edges and range limits, and masking them cannot be
undone later, whereas a stricter set can always be made with ``--min-confidence 2``. Highres depth has no
confidence map.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import Uint16PngConverter, fit_intrinsics, read_pincam, stem_timestamp
from defm_data.convert.sources.depthio import DepthReadError, read_png
from defm_data.format.sample import Intrinsics

DEPTH_DIRS = {"lowres_depth": "lowres_wide_intrinsics", "highres_depth": "wide_intrinsics"}
SENSORS = {"lowres_depth": "ipad-lidar-arkit", "highres_depth": "faro-laser-scan"}
SPLITS = {"Training": "train", "Validation": "val"}


@dataclass
class ArkitScenesOptions(ConverterOptions):
    resolution: str = option("both", "lowres (LiDAR), highres (laser scan) or both",
                             choices=("lowres", "highres", "both"))
    min_confidence: int = option(0, "lowres: invalidate pixels whose ARKit confidence is below this "
                                    "(0 keeps all, 2 = high only)")
    intrinsics_tolerance: float = option(0.002, "seconds: largest depth/pincam timestamp gap accepted")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class ArkitScenes(Uint16PngConverter):
    """ARKitScenes: 5k indoor scans with iPad LiDAR depth and laser-scanner ground truth."""

    name = "arkitscenes"
    summary = "ARKitScenes lowres LiDAR (confidence 0-2) and highres Faro depth, uint16 mm, .pincam intrinsics"
    layout = """ROOT/raw/{Training,Validation}/<vid>/lowres_depth/<vid>_<ts>.png (+ confidence/, lowres_wide_intrinsics)
    ROOT/raw/{Training,Validation}/<vid>/highres_depth/<vid>_<ts>.png (+ wide_intrinsics/)   uint16 mm"""
    Options = ArkitScenesOptions
    options: ArkitScenesOptions
    divisor = 1000.0
    source_encoding = "uint16 png, mm"

    def validate(self) -> None:
        o = self.options
        if o.min_confidence not in (0, 1, 2):
            raise ConversionError(f"arkitscenes: --min-confidence must be 0, 1 or 2, got {o.min_confidence}")
        if not o.intrinsics_tolerance >= 0:
            raise ConversionError("arkitscenes: --intrinsics-tolerance must be >= 0")

    def item_patterns(self) -> tuple[str, ...]:
        r = self.options.resolution
        dirs = DEPTH_DIRS if r == "both" else (f"{r}_depth",)
        return tuple(f"**/{d}/*.png" for d in dirs)

    def _kind(self, item: str) -> str:
        return Path(item).parent.name

    def sensor_for(self, item: str) -> str | None:
        return SENSORS.get(self._kind(item))

    def split_for(self, item: str) -> str:
        for part in Path(item).parts:
            if part in SPLITS:
                return SPLITS[part]
        return "train"

    def _pincams(self, folder: Path) -> tuple[dict[str, Path], list[float], list[Path]]:
        """name → path, and (sorted timestamps, paths) of one intrinsics folder."""
        def make():
            files = sorted(folder.glob("*.pincam")) if folder.is_dir() else []
            by_name = {p.stem: p for p in files}
            stamped = sorted((t, p) for p in files if (t := stem_timestamp(p.name)) is not None)
            return by_name, [t for t, _ in stamped], [p for _, p in stamped]
        return self.cached(("pincams", str(folder)), make, deps=(folder,))

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        p = Path(item)
        folder = self.base / p.parent.parent / DEPTH_DIRS.get(self._kind(item), "")
        by_name, times, paths = self._pincams(folder)
        f = by_name.get(p.stem)
        if f is None and times:
            t = stem_timestamp(p.name)
            if t is not None:
                i = bisect.bisect_left(times, t)
                near = [j for j in (i - 1, i) if 0 <= j < len(times)]
                j = min(near, key=lambda j: abs(times[j] - t))
                if abs(times[j] - t) <= self.options.intrinsics_tolerance + 1e-9:
                    f = paths[j]
        if f is None:
            return None
        w, h, intr = self.required_side(f, read_pincam, reason="bad_intrinsics", item=item)
        return fit_intrinsics(intr, (w, h), (shape[1], shape[0]))

    def invalid_mask(self, item: str, codes: np.ndarray) -> np.ndarray | None:
        if self.options.min_confidence <= 0 or self._kind(item) != "lowres_depth":
            return None
        p = Path(item)
        conf_path = self.base / p.parent.parent / "confidence" / p.name
        if not conf_path.exists():
            raise SkipInput("missing_confidence", f"{item}: no confidence/{p.name} (--min-confidence 0 keeps all)")
        try:
            conf = read_png(conf_path)
        except DepthReadError as e:
            raise SkipInput("unreadable_confidence", str(e)) from None
        if conf.dtype != np.uint8 or conf.max(initial=0) > 2:
            raise SkipInput("bad_confidence", f"{conf_path}: {conf.dtype} max {conf.max()}; ARKit confidence is 0-2")
        return conf < self.options.min_confidence
