"""``tartanground``: TartanGround (Patel et al. 2025), ground-robot trajectories encoded like TartanAir v2.

Layout assumed **(U)**: the docs call the camera setup "similar to TartanAir-v2" and list the same modalities, but
the on-disk file naming has not been checked on a real download, so the file pattern is an option::

    ROOT/ENV/Data_{omni,diff,anymal}/P0000/depth_{lcam,rcam}_{front,back,left,right,top,bottom}/000000_<cam>_depth.png

The default ``--glob '*/Data_*/**/depth_*/*_depth.png'`` also accepts the ``ENV/Data_ground/depth_<cam>/...``
nesting suggested by tartanairpy's download list (``TartanGround_v3_anymal/ENV/Data_ground/depth_lcam_front.zip``);
only folders named ``depth_<one of the 12 pinhole cameras>`` are taken. Decoding is v2's: 4×8-bit PNG = raw
little-endian float32 planar metres, 640×640, fx = fy = 320, cx = cy = 320; the sky is a huge value → ``--max-depth``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from defm_data.convert.converter import option, register

from .tartanair2 import TartanAir2Options, TartanPackedFloat


@dataclass
class TartanGroundOptions(TartanAir2Options):
    glob: str = option("*/Data_*/**/depth_*/*_depth.png", "which files to take (relative glob); the file naming "
                                                          "is assumed to match TartanAir v2 (U)")


@register
class TartanGround(TartanPackedFloat):
    """TartanGround: omnidirectional, differential-drive and legged (ANYmal) robots in 63 simulated environments."""

    name = "tartanground"
    summary = "TartanGround float32-in-RGBA PNG planar depth like TartanAir v2 (naming assumed: --glob)"
    layout = """ROOT/ENV/Data_{omni,diff,anymal}/P0000/depth_{lcam,rcam}_{front,...,bottom}/000000_<cam>_depth.png
    (naming assumed from TartanAir v2: --glob changes it) 4x8-bit PNG = raw LE float32 metres, planar."""
    Options = TartanGroundOptions

    def describe(self, item: str) -> dict[str, str]:
        parts = Path(item).parts  # ENV / Data_x / [trajectory ...] / depth_cam / file
        if len(parts) < 4:
            return {}
        out = {"env": parts[0], "variant": parts[1].removeprefix("Data_")}
        if len(parts) > 4:
            out["trajectory"] = "/".join(parts[2:-2])
        return out
