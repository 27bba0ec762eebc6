"""``shift``: the SHIFT driving dataset (CARLA), depth as 24-bit RGB-packed PNGs inside per-view zip files.

Layout (SHIFT ``discrete/images`` downloads; the zips are read in place, never extracted)::

    ROOT/{split}/{view}/depth.zip  →  members {seq}/{frame:08d}_depth_{view}.png
    e.g. train/front/depth.zip :: 0123-abcd/00000010_depth_front.png

An input is ``"<zip path>::<member>"``. Each PNG is 1280×800 RGB; metres =
``(R + 256·G + 65536·B) / 2^24 · 1000`` (shift-dev ``_load_depth``; the official text divides by ``2^24 − 1``, a
6e-8 relative difference). OpenCV decodes to BGR, so R is channel 2. No invalid marker: the far plane (1000 m,
the sky) is the largest code, made invalid by ``--sky-invalid`` (default on). The lossy ``depth_8bit`` zips are
never used. Planar depth (CARLA's depth camera) **(U)**; intrinsics default to fx = fy = 640, cx = 640, cy = 400
(90° horizontal field of view) **(U)**, overridable from the scalabel frame ``intrinsics``.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.curation import RENDERED_VIDEO_DEDUP
from defm_data.convert.sources.depthio import decode_image
from defm_data.format.sample import DepthSample, Intrinsics

SEP = "::"
FAR_M = 1000.0
CODE_MAX = (1 << 24) - 1


def decode_rgb24_depth(bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(metres float32, 24-bit codes) from an OpenCV BGR uint8 image: code = R + 256·G + 65536·B."""
    b, g, r = (bgr[..., i].astype(np.int64) for i in range(3))
    codes = r + (g << 8) + (b << 16)
    return (codes.astype(np.float64) * (FAR_M / (1 << 24))).astype(np.float32), codes


@dataclass
class ShiftOptions(ConverterOptions):
    views: list[str] = option([], "views to convert (repeatable), e.g. front, left_45; default all found")
    sky_invalid: bool = option(True, "treat the far-plane code (1000 m, the sky) as invalid")
    fx: float = option(640.0, "focal length x in pixels (U: from the 90° FoV; see the scalabel 'intrinsics')")
    fy: float = option(640.0, "focal length y in pixels")
    cx: float = option(640.0, "principal point x")
    cy: float = option(400.0, "principal point y")


@register
class Shift(Converter):
    """SHIFT (Sun et al. 2022): synthetic driving under shifting weather and time of day (CARLA)."""

    name = "shift"
    kind = "synthetic"
    summary = "SHIFT 24-bit RGB-packed depth PNGs read straight from {split}/{view}/depth.zip (1000 m far plane)"
    layout = """ROOT/{split}/{view}/depth.zip -> {seq}/{frame:08d}_depth_{view}.png  (read in place)
    24-bit RGB: metres = (R + 256 G + 65536 B) / 2^24 * 1000; far plane (sky) invalid."""
    Options = ShiftOptions
    # rendered video: drop frames where the camera did not move, and degenerate (constant) renders
    curation_defaults = {"dedup_threshold": RENDERED_VIDEO_DEDUP, "min_depth_spread": 0.01}
    options: ShiftOptions

    def validate(self) -> None:
        o = self.options
        if not (o.fx > 0 and o.fy > 0):
            raise ConversionError(f"shift: focal lengths must be positive, got fx={o.fx}, fy={o.fy}")
        self._zips: dict[str, zipfile.ZipFile] = {}

    def _zip_paths(self) -> list[str]:
        assert self.root is not None
        if self.root.is_file():
            return [self.root.name]
        return [z for z in self.rel_items("**/depth.zip")
                if not self.options.views or Path(z).parent.name in self.options.views]

    def items(self) -> list[str]:
        out = []
        for z in self._zip_paths():
            try:
                with zipfile.ZipFile(self.path(z)) as zf:
                    names = zf.namelist()
            except (OSError, zipfile.BadZipFile) as e:
                self.skip_at_enumeration(z, "bad_zip", f"not a readable zip file ({e})")
                continue
            for m in names:
                if m.endswith(".png") and "_depth_" in m.rsplit("/", 1)[-1] and SEP not in m:
                    out.append(f"{z}{SEP}{m}")
        return sorted(out)

    def _member_bytes(self, item: str) -> bytes:
        zname, member = item.split(SEP, 1)
        zf = self._zips.get(zname)
        if zf is None:
            if len(self._zips) >= 4:  # a unit spans few zips; do not hold every handle open
                self._zips.pop(next(iter(self._zips))).close()
            zf = self._zips[zname] = zipfile.ZipFile(self.path(zname))
        try:
            with zf.open(member) as f:  # streamed and decompressed in memory, nothing extracted
                return f.read()
        except KeyError:
            raise SkipInput("missing_member", f"{item}: no such member in {zname}") from None
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise SkipInput("bad_zip_member", f"{item}: {e}") from None

    def sequence_of(self, item: str) -> str:
        return item.rsplit("/", 1)[0]

    def read(self, item: str) -> Iterator[DepthSample]:
        o = self.options
        data = self._member_bytes(item)
        img = decode_image(data, item, what="PNG")  # size checked against the pixel limit first
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
            raise SkipInput("not_rgb24", f"{item}: expected 8-bit RGB, got {img.dtype} {img.shape}")
        metres, codes = decode_rgb24_depth(img)
        if o.sky_invalid:
            metres[codes >= CODE_MAX] = 0.0
        zname, member = item.split(SEP, 1)
        zparts = Path(zname).parts
        view = zparts[-2] if len(zparts) >= 2 else ""
        yield DepthSample(origin={"path": item}, depth=metres, source_encoding="24-bit rgb png (R+256G+65536B)/2^24"
                          " * 1000 m, in zip", sensor=f"shift-{view}" if view else "shift",
                          split=zparts[-3] if len(zparts) >= 3 else "train",
                          intrinsics=Intrinsics(o.fx, o.fy, o.cx, o.cy),
                          extra={"view": view, "sequence": member.rsplit("/", 1)[0] if "/" in member else ""},
                          max_depth=FAR_M)
