"""``replica``: Replica renders as distributed by iMAP / NICE-SLAM (uint16 PNG, 1/6553.5 m).

Layout (the ``Replica.zip`` of NICE-SLAM / iMAP)::

    ROOT/{scene}/results/depth%06d.png      (+ frame%06d.jpg colour, and ROOT/{scene}/traj.txt)

e.g. ``office0/results/depth000000.png``. Depth is planar, uint16, metres = value / 6553.5 (NICE-SLAM
``png_depth_scale``; 65535 ≙ 10 m), 0 = no depth. Every frame is 1200×680 with fx = fy = 600, cx = 599.5,
cy = 339.5 (NICE-SLAM ``configs/Replica/replica.yaml``). ROOT may also be one scene folder.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from defm_data.convert.converter import Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.curation import RENDERED_VIDEO_DEDUP
from defm_data.convert.sources.depthio import read_png
from defm_data.format.sample import DepthSample, Intrinsics, from_raw

WIDTH, HEIGHT = 1200, 680
DIVISOR = 6553.5
INTRINSICS = Intrinsics(600.0, 600.0, 599.5, 339.5)


@dataclass
class ReplicaOptions(ConverterOptions):
    split: str = option("train", "split recorded in each sample")


@register
class Replica(Converter):
    """Replica (Straub et al. 2019) indoor scans rendered along NICE-SLAM / iMAP trajectories."""

    name = "replica"
    kind = "synthetic"
    summary = "Replica NICE-SLAM/iMAP renders: uint16 PNG / 6553.5 m, 1200x680, f=600"
    layout = """ROOT/{scene}/results/depth%06d.png   (e.g. office0/results/depth000000.png; ROOT may be one scene)
    uint16, metres = value / 6553.5, 0 = invalid, planar."""
    Options = ReplicaOptions
    # rendered video: drop frames where the camera did not move, and degenerate (constant) renders
    curation_defaults = {"dedup_threshold": RENDERED_VIDEO_DEDUP, "min_depth_spread": 0.01}
    options: ReplicaOptions

    def items(self) -> list[str]:
        assert self.root is not None
        pattern = "results/depth*.png" if (self.root / "results").is_dir() else "*/results/depth*.png"
        return self.rel_items(pattern)

    def read(self, item: str) -> Iterator[DepthSample]:
        raw = read_png(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.dtype != np.uint16:
            raise SkipInput("bad_dtype", f"{item}: {raw.dtype} PNG; Replica depth is 16-bit")
        if raw.shape != (HEIGHT, WIDTH):
            raise SkipInput("unexpected_shape", f"{item}: {raw.shape[1]}x{raw.shape[0]}, expected {WIDTH}x{HEIGHT}")
        parts = item.split("/")
        scene = parts[-3] if len(parts) >= 3 else (self.root.name if self.root else "")
        yield from_raw(raw, origin={"path": item}, divisor=DIVISOR, source_encoding="uint16 png, 1/6553.5 m",
                       sensor="replica-render", split=self.options.split, intrinsics=INTRINSICS,
                       extra={"scene": scene})
