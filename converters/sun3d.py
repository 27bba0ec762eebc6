"""``sun3d``: SUN3D RGB-D video sequences (Xiao et al. 2013; ASUS Xtion), bit-rotated uint16 millimetres.

Layout (each sequence as downloaded, e.g. ``brown_bm_1/brown_bm_1``)::

    ROOT/<place>/<sequence>/depth/0000001-000000000000.png
    ROOT/<place>/<sequence>/image/0000001-000000000000.jpg
    ROOT/<place>/<sequence>/intrinsics.txt          3×3 K, row-major ("fx 0 cx / 0 fy cy / 0 0 1")

Depth: the stored uint16 is the millimetre value rotated by 3 bits; ``d = (v >> 3) | (v << 13)`` (16-bit,
SUN3Dsfm ``depthRead.m``), then metres = d / 1000, 0 = invalid. The rotated-back integer is stored bit-exactly.
Intrinsics from the sequence's ``intrinsics.txt`` (none recorded when it is absent).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defm_data.convert.converter import ConverterOptions, option, register
from defm_data.convert.sources.common import Uint16PngConverter, read_matrix_intrinsics, rotate_right_3
from defm_data.format.sample import Intrinsics


@dataclass
class Sun3dOptions(ConverterOptions):
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class Sun3d(Uint16PngConverter):
    """SUN3D: RGB-D videos of indoor places with SfM poses."""

    name = "sun3d"
    summary = "SUN3D sequences: uint16 PNG mm rotated by 3 bits, intrinsics.txt per sequence"
    layout = """ROOT/<place>/<sequence>/depth/*.png   uint16, d = (v>>3)|(v<<13) mm, 0 = invalid
    ROOT/<place>/<sequence>/intrinsics.txt   3x3 K"""
    Options = Sun3dOptions
    options: Sun3dOptions
    patterns = ("**/depth/*.png",)
    divisor = 1000.0
    source_encoding = "uint16 png, mm rotated left by 3 bits"
    sensor = "asus-xtion"

    def decode(self, raw: np.ndarray, item: str) -> np.ndarray:
        return rotate_right_3(raw)

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parent.parent)

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        f = self.base / Path(item).parent.parent / "intrinsics.txt"
        return self.optional_side(f, read_matrix_intrinsics)
