"""``tartanair2``: TartanAir v2, float32 depth packed into 4-channel 8-bit PNGs, all 12 pinhole cameras.

Layout (as unzipped from the TartanAir v2 downloads, tartanairpy)::

    ROOT/ENV/Data_{easy,hard}/P000/depth_{lcam,rcam}_{front,back,left,right,top,bottom}/000000_<cam>_depth.png

Each PNG is 640×640 with 4 channels of 8 bits that *are* the bytes of one little-endian float32 (planar metres):
``cv2.imread(p, IMREAD_UNCHANGED).view('<f4')[..., 0]`` (tartanairpy ``reader.py``), i.e. the bytes in OpenCV's
BGRA channel order, which is how the publisher wrote them with ``cv2.imwrite``. Pinhole cameras with a 90° field of
view: fx = fy = 320, cx = cy = 320. No invalid marker: the sky is a very large value → ``--max-depth``.
Fisheye/equirect modalities (``depth_lcam_fish``, ``..._equirect``) are not pinhole and are never taken.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.curation import RENDERED_VIDEO_DEDUP
from defm_data.convert.sources.depthio import read_png
from defm_data.format.sample import DepthSample, Intrinsics

from .tartanair import tartan_parts

SIZE = 640
INTRINSICS = Intrinsics(320.0, 320.0, 320.0, 320.0)
CAMERAS = tuple(f"{side}_{d}" for side in ("lcam", "rcam") for d in ("front", "back", "left", "right", "top", "bottom"))


def decode_float_png(path: Path, item: str) -> np.ndarray:
    """(H, W) float32 metres from a 4×8-bit PNG holding raw little-endian float32 (OpenCV channel order)."""
    arr = read_png(path, channels="keep")  # a DepthReadError is a SkipInput("unreadable")
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 4:
        raise SkipInput("not_packed_float", f"{item}: expected an 8-bit 4-channel PNG holding float32, "
                                            f"got {arr.dtype} {arr.shape}")
    return np.ascontiguousarray(arr).view("<f4")[..., 0].astype(np.float32)


@dataclass
class TartanAir2Options(ConverterOptions):
    glob: str = option("*/Data_*/P*/depth_*/*_depth.png", "which files to take (relative glob)")
    cameras: list[str] = option(list(CAMERAS), "cameras to convert (repeatable), e.g. lcam_front; default all 12")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid (the sky is a huge value)")
    split: str = option("train", "split recorded in each sample")


class TartanPackedFloat(Converter):
    """Shared by TartanAir v2 and TartanGround: same cameras, same packed-float PNG encoding."""

    kind = "synthetic"
    options: TartanAir2Options
    # rendered video: drop frames where the camera did not move, and degenerate (constant) renders
    curation_defaults = {"dedup_threshold": RENDERED_VIDEO_DEDUP, "min_depth_spread": 0.01}

    def validate(self) -> None:
        o = self.options
        bad = [c for c in o.cameras if c not in CAMERAS]
        if bad or not o.cameras:
            raise ConversionError(f"{self.name}: --cameras must be among {', '.join(CAMERAS)}; got {o.cameras}")
        if not o.max_depth > 0:
            raise ConversionError(f"{self.name}: --max-depth must be positive, got {o.max_depth}")

    @staticmethod
    def camera_of(item: str) -> str:
        return Path(item).parent.name.removeprefix("depth_")

    def items(self) -> list[str]:
        return [it for it in self.rel_items(self.options.glob) if self.camera_of(it) in self.options.cameras]

    def describe(self, item: str) -> dict[str, str]:
        return tartan_parts(item)

    def read(self, item: str) -> Iterator[DepthSample]:
        depth = decode_float_png(self.path(item), item)
        if depth.shape != (SIZE, SIZE):
            raise SkipInput("unexpected_shape", f"{item}: {depth.shape[1]}x{depth.shape[0]}, expected {SIZE}x{SIZE}")
        cam = self.camera_of(item)
        yield DepthSample(origin={"path": item}, depth=depth, source_encoding="float32 packed in RGBA8 png, metres",
                          sensor=f"{self.name}-{cam}", split=self.options.split, intrinsics=INTRINSICS,
                          extra={**self.describe(item), "camera": cam}, max_depth=self.options.max_depth)


@register
class TartanAir2(TartanPackedFloat):
    """TartanAir v2: 65+ simulated environments, 12 pinhole cameras per pose (6 directions × stereo)."""

    name = "tartanair2"
    summary = "TartanAir v2 float32-in-RGBA PNG planar depth, 12 cameras (640x640, f=320)"
    layout = """ROOT/ENV/Data_{easy,hard}/P000/depth_{lcam,rcam}_{front,...,bottom}/000000_<cam>_depth.png  (12 cams)
    4x8-bit PNG = raw little-endian float32 metres (cv2 channel order), planar; sky = huge value."""
    Options = TartanAir2Options
