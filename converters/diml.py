"""``diml``: DIML/CVL RGB-D (Cho et al. 2021): indoor Kinect v2 and outdoor ZED stereo, uint16 millimetres.

Layout (the DIML/CVL downloads)::

    ROOT/indoor/<scene>/<date>/<batch>/up_png/<name>_ud.png        Kinect v2 depth aligned to the colour image
    ROOT/indoor/<scene>/<date>/<batch>/col/<name>_c.png
    ROOT/outdoor/<scene>/<batch>/depth/<name>_depth.png            ZED stereo depth
    ROOT/outdoor/<scene>/<batch>/conf/<name>_conf.png              uint8 stereo confidence, 0-255
    ROOT/outdoor/<scene>/<batch>/left/<name>_left.png

also the LR test copies' ``.../depth_filled/*.png`` (``--indoor-dirs``). Depth: uint16, metres = value / 1000,
0 = invalid **(U: only third-party loaders checked)**. Indoor HR 1344×756 / LR 512×288, outdoor HR 1920×1080 /
LR 640×384. No intrinsics ship with these folders, so none are recorded.

Outdoor confidence: a pixel with ``conf / 255 < --conf-threshold`` is invalid. The default 0.9 follows the DIML
technical report as quoted by third-party loaders **(U)** (which also use 0.6): outdoor depth is computed by a
stereo matcher, and its low-confidence pixels are mismatches — wrong metres, not sensor-like noise — so the
stricter mask is the safer default for metric pretraining. ``--conf-threshold 0`` keeps every pixel (and then an
outdoor frame without a confidence map is converted unmasked; otherwise it is skipped, ``missing_confidence``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defm_data.convert.converter import ConversionError, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.common import Uint16PngConverter
from defm_data.convert.sources.depthio import DepthReadError, read_png


@dataclass
class DimlOptions(ConverterOptions):
    conf_threshold: float = option(0.9, "outdoor: pixels with conf/255 below this are invalid (0 = keep all)")
    scenes: str = option("both", "indoor, outdoor or both", choices=("indoor", "outdoor", "both"))
    indoor_dirs: list[str] = option(["up_png", "depth_filled"], "indoor depth folder names (repeatable)")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class Diml(Uint16PngConverter):
    """DIML/CVL RGB-D: 2M indoor (Kinect v2) and outdoor (ZED stereo) frames from Korea."""

    name = "diml"
    summary = "DIML/CVL RGB-D indoor (Kinect v2) and outdoor (ZED, conf mask): uint16 mm PNGs"
    layout = """ROOT/indoor/<scene>/<date>/<batch>/up_png/*_ud.png        uint16 mm (Kinect v2)
    ROOT/outdoor/<scene>/<batch>/depth/*_depth.png + conf/*_conf.png   uint16 mm + uint8 confidence"""
    Options = DimlOptions
    options: DimlOptions
    divisor = 1000.0
    source_encoding = "uint16 png, mm"

    def validate(self) -> None:
        if not 0.0 <= self.options.conf_threshold <= 1.0:
            raise ConversionError(f"diml: --conf-threshold must be in [0, 1], got {self.options.conf_threshold}")

    def item_patterns(self) -> tuple[str, ...]:
        o = self.options
        pats: list[str] = []
        if o.scenes in ("indoor", "both"):
            pats += [f"**/{d}/*.png" for d in o.indoor_dirs]
        if o.scenes in ("outdoor", "both"):
            pats.append("**/depth/*_depth.png")
        return tuple(pats)

    def _outdoor(self, item: str) -> bool:
        p = Path(item)
        return p.parent.name == "depth" and p.name.endswith("_depth.png")

    def sensor_for(self, item: str) -> str:
        return "zed-stereo" if self._outdoor(item) else "kinect-v2"

    def extra_for(self, item: str) -> dict:
        return {"scene_type": "outdoor" if self._outdoor(item) else "indoor"}

    def invalid_mask(self, item: str, codes: np.ndarray) -> np.ndarray | None:
        th = self.options.conf_threshold
        if not self._outdoor(item) or th <= 0:
            return None
        p = Path(item)
        conf_path = self.base / p.parent.parent / "conf" / (p.name[: -len("_depth.png")] + "_conf.png")
        if not conf_path.exists():
            raise SkipInput("missing_confidence", f"{item}: no {conf_path.relative_to(self.base)} "
                                                  "(--conf-threshold 0 converts without it)")
        try:
            conf = read_png(conf_path)
        except DepthReadError as e:
            raise SkipInput("unreadable_confidence", str(e)) from None
        if conf.dtype != np.uint8:
            raise SkipInput("bad_confidence", f"{conf_path}: {conf.dtype}; expected 8-bit confidence 0-255")
        return conf.astype(np.float64) / 255.0 < th
