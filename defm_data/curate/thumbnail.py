"""The encoder-free descriptor ``thumbnail``: a small log-depth image, centred and normalised, for finding copies
and near-copies of a frame where no trained encoder is at hand.

For a frame of metric depth ``D`` (metres; 0, negative, NaN or inf are holes) and a side ``S`` (default 16):

1. the whole frame is squashed to ``S × S`` cells (aspect not kept, as the encoders' ``resize`` mode does); each
   cell holds ``w``, the fraction of its pixels that are valid, and ``L``, the log of the mean depth over its
   *valid* pixels (an area average of ``D·valid`` divided by one of ``valid``, so holes never blend into depth);
2. the cells are centred on the frame's weighted mean log depth, ``m = Σ w·L / Σ w``,
3. and weighted by their valid fraction: ``v = w · (L − m)`` (a cell that is mostly holes counts little; an empty
   cell is 0);
4. ``v / ‖v‖``: a unit vector of ``S²`` values.

So the cosine similarity of two descriptors is the (valid-weighted) correlation of their log-depth layouts: a copy
gives 1; 2 mm of sensor noise, a few per cent of holes, a camera moved by a centimetre or a crop rescaled back move
it little; a global scale ``D → s·D`` (a ±3 % calibration error) shifts ``L`` by ``log s`` and leaves the
descriptor as it was up to rounding (the centring removes it). Another scene gives a lower value, but the
descriptor sees a frame's layout, not its objects: two views of the same floor with different small objects on it
can be as close as a noisy copy (a trained encoder is the tool for those).

A frame with no depth structure (no valid pixel, or a log depth that varies by less than ``1e-4`` — one
hundredth of a per cent — over the frame) has no direction to describe: its descriptor is all zeros, which the
curation counts as ``zero_embedding`` instead of comparing noise.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

DEFAULT_SIZE = 16
#: below this spread of the (weighted) log depth, a frame counts as flat and gets the zero descriptor
FLAT_LOG_STD = 1e-4
MAX_SIZE = 128  # 16384 values: beyond this a "thumbnail" is no longer small


def check_size(size: int) -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 2 <= int(size) <= MAX_SIZE:
        raise ValueError(f"thumbnail size must be an integer in [2, {MAX_SIZE}], got {size!r}")
    return int(size)


def thumbnail(depth: np.ndarray, size: int = DEFAULT_SIZE) -> np.ndarray:
    """The descriptor (``size * size`` float32 values, unit length or all zeros) of one (H, W) depth frame."""
    size = check_size(size)
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1:
        raise ValueError(f"thumbnail: expected an (H, W) depth frame, got shape {d.shape}")
    valid = (d > 0) & (d < np.inf)  # NaN compares False: a hole, like 0, a negative value and inf
    metres = np.where(valid, d, np.float32(0.0))
    # INTER_AREA: the exact mean over each cell's pixels when shrinking (bilinear where a side grows)
    interp = cv2.INTER_AREA if d.shape[0] >= size and d.shape[1] >= size else cv2.INTER_LINEAR
    total_m = cv2.resize(metres, (size, size), interpolation=interp).astype(np.float64)
    w = np.clip(cv2.resize(valid.astype(np.float32), (size, size), interpolation=interp), 0.0, 1.0).astype(np.float64)
    out = np.zeros(size * size, np.float32)
    has = (w > 1e-6) & (total_m > 0)
    if not has.any():
        return out
    w = np.where(has, w, 0.0)
    cell = np.zeros_like(total_m)
    cell[has] = np.log(total_m[has] / w[has])  # the log of the cell's mean valid depth
    total = float(w.sum())
    mean = float((w * cell).sum() / total)
    centred = np.where(has, cell - mean, 0.0)
    # the spread of the log depth over the frame, independent of how many cells there are
    if float(np.sqrt((w * centred * centred).sum() / total)) < FLAT_LOG_STD:
        return out
    v = w * centred
    out[:] = (v / float(np.sqrt((v * v).sum()))).reshape(-1)
    return out


def thumbnails(depths: Sequence[np.ndarray], size: int = DEFAULT_SIZE) -> np.ndarray:
    """(B, size * size) float32: :func:`thumbnail` of each frame."""
    size = check_size(size)
    out = np.zeros((len(depths), size * size), np.float32)
    for i, d in enumerate(depths):
        out[i] = thumbnail(d, size)
    return out


def describe(size: int = DEFAULT_SIZE) -> dict:
    """What identifies the descriptor (the store's encoder description): its definition's name, version and size."""
    return {"name": "thumbnail", "kind": "descriptor", "version": 1, "input_size": check_size(size),
            "dim": check_size(size) ** 2, "flat_log_std": FLAT_LOG_STD}


__all__ = ["DEFAULT_SIZE", "describe", "thumbnail", "thumbnails"]
