"""``folder``: any directory tree of depth files, with the unit given on the command line.

Reads 16/8-bit PNG, ``.npy`` (plain numeric arrays only, never pickles), ``.pfm``, ``.tif``/``.tiff`` and binary
``.pgm`` (P5, big-endian samples as the standard says). Integer files need ``--scale`` (metres per unit); float files
are metres. ``sensor`` is recorded as given, or null when ``--sensor`` is not.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from defm_data.convert.converter import ConversionError, Converter, ConverterOptions, SkipInput, option, register
from defm_data.convert.sources.depthio import DEPTH_SUFFIXES, read_depth_file
from defm_data.format.sample import DepthSample, Intrinsics, divisor_from_scale, from_raw


@dataclass
class FolderOptions(ConverterOptions):
    scale: float | None = option(None, "metres per stored unit (0.001 for mm PNGs); integer files require it, "
                                       "float files default to 1 (already metres)")
    invalid: list[float] = option([], "raw values that mean 'no depth' (repeatable), e.g. --invalid 65535")
    glob: str = option("**/*", "which files to take (relative glob); only depth suffixes are used")
    fx: float | None = option(None, "focal length x in pixels, if known")
    fy: float | None = option(None, "focal length y in pixels (default fx)")
    cx: float | None = option(None, "principal point x (default (W-1)/2)")
    cy: float | None = option(None, "principal point y (default (H-1)/2)")
    sensor: str | None = option(None, "sensor or camera name recorded in each sample (default: null, unknown)")
    split: str = option("train", "split recorded in each sample")
    max_depth: float = option(1000.0, "depth beyond this many metres becomes invalid")


@register
class Folder(Converter):
    name = "folder"
    kind = "generic"
    summary = "any tree of depth files (16/8-bit PNG, .npy, .pfm, .tiff, binary .pgm) with --scale metres per unit"
    layout = """ROOT/**/*.{png,npy,pfm,tif,tiff,pgm}   (any nesting; files sorted by relative path)
    8-bit RGB files whose three channels are equal are read as one channel; .pgm is a binary (P5) PGM,
    big-endian as the standard says."""
    Options = FolderOptions
    options: FolderOptions

    def validate(self) -> None:
        o = self.options
        if o.scale is not None and not o.scale > 0:
            raise ConversionError(f"folder: --scale must be positive, got {o.scale}")

    def items(self) -> list[str]:
        return [p for p in self.rel_items(self.options.glob) if p.lower().endswith(DEPTH_SUFFIXES)]

    def read(self, item: str) -> Iterator[DepthSample]:
        o = self.options
        raw = read_depth_file(self.path(item))  # a DepthReadError is a SkipInput("unreadable")
        if raw.ndim != 2:
            raise SkipInput("not_2d", f"array of shape {raw.shape}")
        is_int = np.issubdtype(raw.dtype, np.integer)
        if is_int and o.scale is None:
            raise SkipInput("needs_scale", f"integer depth ({raw.dtype}) but no --scale given")
        h, w = raw.shape
        intr = None
        if o.fx:
            intr = Intrinsics(o.fx, o.fy or o.fx, o.cx if o.cx is not None else (w - 1) / 2,
                              o.cy if o.cy is not None else (h - 1) / 2)
        enc = f"{raw.dtype} {item.rsplit('.', 1)[-1]}" + (f", {o.scale} m/unit" if o.scale else ", metres")
        yield from_raw(raw, origin={"path": item}, divisor=divisor_from_scale(o.scale) if is_int else None,
                       scale=o.scale if o.scale is not None else 1.0, invalid=tuple(o.invalid),
                       source_encoding=enc, sensor=o.sensor, split=o.split, intrinsics=intr, max_depth=o.max_depth)
