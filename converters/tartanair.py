"""``tartanair``: TartanAir v1 (Wang et al. 2020), planar depth in ``.npy`` files, metres.

Layout (as unzipped from the TartanAir v1 downloads)::

    ROOT/ENV/{Easy,Hard}/P000/depth_{left,right}/000000_{left,right}_depth.npy

Each file is a 640×480 array of planar depth in metres (fx = fy = 320, cx = 320, cy = 240; stereo baseline
0.25 m). The docs call the data "16-bit" but loaders read float32 **(U)**: any float dtype (float16/32/64) is
accepted and converted exactly; an integer array is refused with a named reason (its unit would be a guess).
There is no invalid marker: the sky is a very large value (~1e4 m), which ``--max-depth`` (default 1000 m) turns
into invalid pixels.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.curation import RENDERED_VIDEO_DEDUP
from defm_data.convert.sources.depthio import read_npy
from defm_data.format.sample import DepthSample, Intrinsics

WIDTH, HEIGHT = 640, 480
INTRINSICS = Intrinsics(320.0, 320.0, 320.0, 240.0)
CAMERAS = ("left", "right")


@dataclass
class TartanAirOptions(ConverterOptions):
    glob: str = option("*/*/P*/depth_*/*_depth.npy", "which files to take (relative glob)")
    cameras: list[str] = option(list(CAMERAS), "cameras to convert (repeatable): left, right")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid (the sky is ~1e4 m)")
    split: str = option("train", "split recorded in each sample")


def tartan_parts(item: str) -> dict[str, str]:
    """env / difficulty / trajectory from ``ENV/DIFF/Pnnn/depth_cam/file`` (empty strings when shallower)."""
    parts = Path(item).parts
    if len(parts) < 5:
        return {}
    return {"env": parts[-5], "difficulty": parts[-4], "trajectory": parts[-3]}


@register
class TartanAir(Converter):
    """TartanAir v1: simulated stereo trajectories in 30 environments (planar float depth, sky = huge value)."""

    name = "tartanair"
    kind = "synthetic"
    summary = "TartanAir v1 .npy planar depth in metres (640x480, f=320); sky -> invalid via --max-depth"
    layout = """ROOT/ENV/{Easy,Hard}/P000/depth_{left,right}/000000_{left,right}_depth.npy
    float metres (float32; float16 accepted), planar; sky = very large value."""
    Options = TartanAirOptions
    # rendered video: drop frames where the camera did not move, and degenerate (constant) renders
    curation_defaults = {"dedup_threshold": RENDERED_VIDEO_DEDUP, "min_depth_spread": 0.01}
    options: TartanAirOptions

    def validate(self) -> None:
        o = self.options
        bad = [c for c in o.cameras if c not in CAMERAS]
        if bad or not o.cameras:
            raise ConversionError(f"tartanair: --cameras must be among {CAMERAS}, got {o.cameras}")
        if not o.max_depth > 0:
            raise ConversionError(f"tartanair: --max-depth must be positive, got {o.max_depth}")

    def _camera(self, item: str) -> str:
        return Path(item).parent.name.removeprefix("depth_")

    def items(self) -> list[str]:
        return [it for it in self.rel_items(self.options.glob) if self._camera(it) in self.options.cameras]

    def read(self, item: str) -> Iterator[DepthSample]:
        raw = read_npy(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.dtype.kind != "f":
            raise SkipInput("bad_dtype", f"{item}: {raw.dtype} array; TartanAir depth is float metres")
        if raw.shape != (HEIGHT, WIDTH):
            raise SkipInput("unexpected_shape", f"{item}: shape {raw.shape}, expected ({HEIGHT}, {WIDTH})")
        cam = self._camera(item)
        yield DepthSample(origin={"path": item}, depth=raw.astype(np.float32),
                          source_encoding=f"{raw.dtype} npy, metres", sensor=f"tartanair-{cam}",
                          split=self.options.split, intrinsics=INTRINSICS,
                          extra={**tartan_parts(item), "camera": cam}, max_depth=self.options.max_depth)
