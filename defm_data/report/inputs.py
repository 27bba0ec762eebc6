"""The inputs a manifest's skip examples name, found again under the set's recorded input folder and drawn where
they can be read, so a person sees what was passed over (a frame that is all holes, a wrong unit, a bad file).

An example reads ``<input path>: <why>``; the path is looked up under the manifest's ``input`` folder and read only
if it stays inside that folder (links resolved) and is a depth file the converters' readers know, through those
readers (:func:`defm_data.convert.sources.depthio.read_depth_file`: the file-size and pixel limits hold, so a
decompression bomb is refused again, not decoded). The raw array is drawn in its own unit: the converter's unit
conversion is not applied.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..convert.converter import SkipInput
from ..convert.sources.depthio import DEPTH_SUFFIXES, read_depth_file
from ..sets.preview import HOLE_GREY, PERCEPTUAL, colorize
from .grid import tile_image
from .html import png_uri


@dataclass
class InputPicture:
    """What the report can show of one skip example's input: a picture, or why there is none."""

    path: str | None  # the input's path relative to the input folder, when it was found
    uri: str | None = None
    note: str = ""


def _find(root: Path, example: str) -> tuple[str, Path] | None:
    """The input file an example names: the longest ``<path>:`` prefix that is a file inside ``root``."""
    real_root = os.path.realpath(root)
    cuts = [i for i, c in enumerate(example) if c == ":"] + [len(example)]
    for cut in sorted(cuts, reverse=True):
        rel = example[:cut].strip()
        if not rel or os.path.isabs(rel) or "\0" in rel:
            continue
        p = root / rel
        try:
            real = os.path.realpath(p)
        except (OSError, ValueError):
            continue
        if os.path.commonpath([real_root, real]) == real_root and os.path.isfile(real):
            return rel, Path(real)
    return None


def raw_to_depth(arr: np.ndarray) -> np.ndarray:
    """A raw input array as something to colour: its first channel as float32, non-finite and ≤ 0 as holes."""
    a = np.asarray(arr)
    if a.ndim == 3:
        a = a[..., 0]
    a = a.astype(np.float32)
    a[~np.isfinite(a) | (a <= 0)] = 0
    return a


def input_picture(root: Path | None, example: str) -> InputPicture:
    if root is None:
        return InputPicture(None, note="the input folder is not on this machine")
    found = _find(root, example)
    if found is None:
        return InputPicture(None, note="not found under the input folder")
    rel, real = found
    if real.suffix.lower() not in DEPTH_SUFFIXES:
        return InputPicture(rel, note=f"not a depth image file ({real.suffix or 'no suffix'})")
    try:
        a = raw_to_depth(read_depth_file(real))
    except (SkipInput, OSError, ValueError) as e:
        return InputPicture(rel, note=f"not readable: {str(e)[:160]}")
    if a.ndim != 2 or not a.size:
        return InputPicture(rel, note=f"not an image (shape {a.shape})")
    valid = a[a > 0]
    if not valid.size:
        return InputPicture(rel, png_uri(colorize(a, cmap=PERCEPTUAL, hole=HOLE_GREY)),
                            "every pixel is 0 or invalid")
    lo, hi = (float(x) for x in np.percentile(valid, [1, 99]))
    return InputPicture(rel, png_uri(tile_image(a, lo, max(hi, lo * 1.01 + 1e-6))),
                        f"raw values {lo:.4g}–{hi:.4g} (the file's own unit)")
