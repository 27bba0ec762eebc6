"""``vkitti2``: Virtual KITTI 2 (Cabon et al. 2020), uint16 centimetres, 65535 = sky.

Layout (``vkitti_2.0.3_depth.tar`` and ``vkitti_2.0.3_textgt.tar.gz`` unpacked into one root, or the text
ground truth elsewhere with ``--textgt``)::

    ROOT/Scene{01,02,06,18,20}/<variant>/frames/depth/Camera_{0,1}/depth_00000.png
    TEXTGT/Scene01/<variant>/intrinsic.txt   header "frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]", then one row
                                             per frame and camera

``<variant>`` is clone, fog, morning, overcast, rain, sunset, 15-deg-left, ... Depth is planar ("distance to the
camera plane"), uint16 centimetres, metres = value / 100; 65535 means clipped at 655.35 m (the sky) and is
invalid. Intrinsics come from ``intrinsic.txt`` for the frame and camera (none recorded when it is missing).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from defm_data.convert.converter import ConversionError, ConverterOptions, option, register
from defm_data.convert.sources.common import SideFileError, Uint16PngConverter, find_part, read_text
from defm_data.format.sample import Intrinsics

_FRAME = re.compile(r"depth_(\d+)\.png$")


@dataclass
class Vkitti2Options(ConverterOptions):
    textgt: str | None = option(None, "root of the unpacked vkitti_2.0.3_textgt (default: the input root)")
    variants: list[str] = option([], "variants to convert (repeatable, e.g. clone); default all")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


def read_vkitti_intrinsics(path: Path) -> dict[tuple[int, int], Intrinsics]:
    """(frame, camera) → intrinsics from a VKITTI2 ``intrinsic.txt``."""
    lines = [ln.split() for ln in read_text(path).splitlines() if ln.strip()]
    if not lines or lines[0][:2] != ["frame", "cameraID"]:
        raise SideFileError(f"{path}: expected a 'frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]' header")
    out: dict[tuple[int, int], Intrinsics] = {}
    for n, row in enumerate(lines[1:], start=2):
        try:
            frame, cam, fx, fy, cx, cy = int(row[0]), int(row[1]), *map(float, row[2:6])
        except (IndexError, ValueError):
            raise SideFileError(f"{path} line {n}: expected 6 columns, got {' '.join(row)!r}") from None
        out[(frame, cam)] = Intrinsics(fx, fy, cx, cy)
    return out


@register
class Vkitti2(Uint16PngConverter):
    """Virtual KITTI 2: synthetic clones of KITTI sequences under varied conditions."""

    name = "vkitti2"
    kind = "synthetic"
    summary = "Virtual KITTI 2: uint16 cm PNGs, 65535 (sky) invalid; intrinsic.txt per scene variant"
    layout = """ROOT/SceneNN/<variant>/frames/depth/Camera_{0,1}/depth_00000.png   uint16 cm, 65535 = sky
    TEXTGT/SceneNN/<variant>/intrinsic.txt (frame cameraID fx fy cx cy); --textgt, default ROOT"""
    Options = Vkitti2Options
    options: Vkitti2Options
    patterns = ("**/frames/depth/Camera_*/depth_*.png",)
    divisor = 100.0
    invalid_codes = (65535,)
    source_encoding = "uint16 png, cm (65535 = sky)"
    sensor = "vkitti2-render"

    def validate(self) -> None:
        if self.options.textgt and not Path(self.options.textgt).is_dir():
            raise ConversionError(f"vkitti2: --textgt {self.options.textgt} is not a folder")

    def accept(self, item: str) -> bool:
        return not self.options.variants or self._variant_dir(item).name in self.options.variants

    def _variant_dir(self, item: str) -> Path:
        parts = Path(item).parts
        i = find_part(item, {"frames"})
        return Path(*parts[:i]) if i else Path(".")

    def sequence_of(self, item: str) -> str:
        return str(Path(item).parent)

    def intrinsics_for(self, item: str, shape: tuple[int, int]) -> Intrinsics | None:
        base = Path(self.options.textgt) if self.options.textgt else self.base
        f = base / self._variant_dir(item) / "intrinsic.txt"
        table = self.optional_side(f, read_vkitti_intrinsics)
        m = _FRAME.search(item)
        cam = Path(item).parent.name.removeprefix("Camera_")
        if table is None or m is None or not cam.isdigit():
            return None
        return table.get((int(m.group(1)), int(cam)))
