"""``redwood``: Redwood RGB-D scans (Choi et al.; PrimeSense / Kinect-class sensors), uint16 millimetres.

Layout (the Redwood indoor and object scans, and Open3D's ``RGBD`` test data)::

    ROOT/<sequence>/depth/00000.png            (or any folder whose name contains "depth", e.g.
    ROOT/<sequence>/image/00000.jpg             livingroom1-depth-clean/00000.png)
    ROOT/<sequence>/camera_intrinsic.json      optional, Open3D format (column-major intrinsic_matrix)

Depth: uint16 PNG, millimetres, 0 = invalid. Intrinsics: ``camera_intrinsic.json`` in the sequence folder or the
root when present; else, for 640×480 frames in the documented layout (``<sequence>/depth/`` or a
``*-depth-clean``/``*-depth`` folder), the PrimeSense defaults fx = fy = 525, cx = 319.5, cy = 239.5 that Open3D
uses for these frames (``--default-intrinsics``, on by default). Any other frame gets null intrinsics unless
``camera_intrinsic.json`` gives them: a 640×480 PNG elsewhere is not known to be a PrimeSense frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from defm_data.convert.converter import ConverterOptions, option, register
from defm_data.convert.sources.common import Uint16PngConverter, fit_intrinsics, read_open3d_intrinsics
from defm_data.format.sample import Intrinsics

PRIMESENSE_DEFAULT = Intrinsics(525.0, 525.0, 319.5, 239.5)
#: the Redwood indoor releases' depth folders (``livingroom1-depth-clean``, ``...-depth-simulated``)
REDWOOD_DEPTH_FOLDERS = ("-depth", "-depth-clean", "-depth-simulated")


@dataclass
class RedwoodOptions(ConverterOptions):
    default_intrinsics: bool = option(True, "without camera_intrinsic.json, record the PrimeSense defaults "
                                            "(525, 525, 319.5, 239.5) for 640x480 frames in the Redwood layout "
                                            "(<sequence>/depth/ or *-depth[-clean]/); others get none")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class Redwood(Uint16PngConverter):
    """Redwood indoor / object RGB-D scans: uint16 mm PNG folders."""

    name = "redwood"
    summary = "Redwood RGB-D scans: uint16 mm PNGs in */depth*/ folders; PrimeSense default intrinsics"
    layout = """ROOT/<sequence>/depth/00000.png   (any folder named *depth*), uint16 mm, 0 = invalid
    optional camera_intrinsic.json (Open3D format) in ROOT/<sequence>/ or ROOT/; else 525/525/319.5/239.5 at 640x480"""
    Options = RedwoodOptions
    options: RedwoodOptions
    patterns = ("**/*depth*/*.png",)
    divisor = 1000.0
    source_encoding = "uint16 png, mm"
    sensor = "redwood-primesense"

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        h, w = shape
        seq = Path(item).parent.parent
        for folder in (seq, Path(".")):
            f = self.base / folder / "camera_intrinsic.json"
            got = self.optional_side(f, read_open3d_intrinsics)
            if got is not None:
                cw, ch, intr = got
                return fit_intrinsics(intr, (cw, ch), (w, h))
        if self.options.default_intrinsics and (w, h) == (640, 480) and in_documented_layout(item):
            return PRIMESENSE_DEFAULT
        return None


def in_documented_layout(item: str) -> bool:
    """``<sequence>/depth/<frame>.png`` or ``.../<name>-depth[-clean]/<frame>.png`` (the Redwood and Open3D
    releases), the layouts whose frames are known to come from the PrimeSense camera."""
    folder = Path(item).parent.name
    return len(Path(item).parts) >= 2 and (folder == "depth" or folder.endswith(REDWOOD_DEPTH_FOLDERS))
