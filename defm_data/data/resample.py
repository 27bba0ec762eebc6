"""Resizing metric depth without blending holes into valid depth (the multi-crop's and the metres-first input
path's resamplers; see :mod:`defm_data.data.multicrop`, step 2).

* ``nearest``: centre-aligned nearest neighbour (every output value is an input value);
* ``hole_aware``: area (down-scaling) / bilinear (up-scaling) average over *valid* source pixels only
  (normalised convolution: ``resize(D·valid) / resize(valid)``). An output pixel is a hole exactly when its nearest
  source pixel is a hole, so both modes give the same hole mask.
"""
from __future__ import annotations

import cv2
import numpy as np

RESAMPLE = ("nearest", "hole_aware")


def _nearest_index(n_in: int, n_out: int) -> np.ndarray:
    """Centre-aligned nearest source index for each output pixel."""
    idx = np.floor((np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out)).astype(np.int64)
    return np.minimum(idx, n_in - 1)


def resize_nearest(crop: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Nearest-neighbour resize of a depth crop; every output value is one of the input values."""
    rows = _nearest_index(crop.shape[0], out_h)
    cols = _nearest_index(crop.shape[1], out_w)
    return np.ascontiguousarray(crop[rows[:, None], cols[None, :]], dtype=np.float32)


def resize_hole_aware(crop: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Average of valid source pixels only; hole where the nearest source pixel is a hole (see module doc)."""
    crop = np.ascontiguousarray(crop, dtype=np.float32)
    valid = (crop > 0).astype(np.float32)
    h, w = crop.shape
    interp = cv2.INTER_AREA if (out_h <= h and out_w <= w) else cv2.INTER_LINEAR
    num = cv2.resize(crop * valid, (out_w, out_h), interpolation=interp)
    den = cv2.resize(valid, (out_w, out_h), interpolation=interp)
    near_valid = resize_nearest(valid, out_h, out_w) > 0
    keep = near_valid & (den > 1e-6)
    out = np.where(keep, num / np.where(keep, den, 1.0), 0.0).astype(np.float32)
    out[out <= 0] = 0.0  # float rounding can never make a valid average non-positive, but keep the invariant hard
    return out


def resize_depth(depth: np.ndarray, out_h: int, out_w: int, resample: str = "nearest") -> np.ndarray:
    """``depth`` resized in metres with ``resample`` (one of :data:`RESAMPLE`)."""
    if resample == "nearest":
        return resize_nearest(depth, out_h, out_w)
    if resample == "hole_aware":
        return resize_hole_aware(depth, out_h, out_w)
    raise ValueError(f"resample must be one of {RESAMPLE}, got {resample!r}")
