"""The CPU kernels of :func:`defm_data.data.transforms.log1p3`: the presets' op sequences, the same bits, less time.

Three things make them fast without changing a bit:

* **pieces**: each image is processed in pieces of :data:`PIECE` elements, so a piece's input and its three output
  channels stay in the core's cache while every operation of the sequence passes over them; only the min-max
  channel needs a second pass, after the image's min and max are known;
* **numpy arithmetic**: the divisions, clips and the ``(x - mean) / std`` normalisation are IEEE float32 operations
  with the same bits in numpy as in torch, and numpy's per-call cost is a fraction of torch's; ``nan_to_num``,
  ``clamp`` and ``log1p`` stay torch's own (numpy's ``log1p`` does not share torch's bits);
* **no full-image masks**: holes are made exactly +0.0 before ``log1p`` where the preset allows it, and reductions
  skip them by bit tricks instead of ``where`` (see :func:`min_positive`).

A piece boundary is a multiple of 64 elements from the image's start, so every piece but an image's last fills whole
SIMD vectors and the bits cannot depend on where a piece ends.
"""
from __future__ import annotations

import math

import numpy as np
import torch

#: elements per piece: input + 3 output channels of one piece (1 MiB) fit in a core's L2 cache
PIECE = 1 << 16

#: below this depth log1p could round to 0 and a valid pixel would look like a hole to :func:`min_positive`
SMALLEST_SAFE_DEPTH = np.float32(2.0 ** -60)

_DEFM_MAX_DEPTH = 100.0  # metres: the release's clip and far-range scale
_LOG1P_100 = np.float32(math.log1p(100.0))
_LOG1P_10 = np.float32(math.log1p(10.0))
_LOG1P_9 = np.float32(math.log1p(9.0))  # == log(10), the release's mid-range scale
_ZERO, _ONE = np.float32(0.0), np.float32(1.0)

#: float32 (3,) mean and std as numpy scalars, or None for the identity
NumpyMeanStd = tuple[tuple[np.float32, np.float32, np.float32], tuple[np.float32, np.float32, np.float32]] | None


def _pieces(p: int) -> list[slice]:
    return [slice(a, min(a + PIECE, p)) for a in range(0, p, PIECE)]


def _normalize(x: np.ndarray, c: int, mean_std: NumpyMeanStd) -> None:
    """Channel ``c`` in place, in torchvision Normalize's order of operations (subtract, then divide)."""
    if mean_std is not None:
        np.subtract(x, mean_std[0][c], out=x)
        np.divide(x, mean_std[1][c], out=x)


def min_positive(a: np.ndarray, scratch: np.ndarray) -> np.float32:
    """Minimum over the positive entries of 1-D float32 ``a`` whose other entries are +0.0; +inf if none.

    Seen as uint32, ``bits - 1`` maps +0.0 to the largest uint32 and keeps the order of every positive float, so a
    plain min skips the zeros without a mask. ``scratch`` is a uint32 buffer at least as long as ``a``.
    """
    below = int(np.subtract(a.view(np.uint32), np.uint32(1), out=scratch[:a.size]).min())
    if below == 0xFFFFFFFF:  # every entry +0.0
        return np.float32(np.inf)
    return np.array(below + 1, np.uint32).view(np.float32)[()]


def defm_channels(t: torch.Tensor, mean_std: NumpyMeanStd) -> torch.Tensor:
    """(N,H,W) CPU float32 → (N,3,H,W): the release's op sequence, element for element.

    ``nan_to_num`` → ``clamp(0, 100)`` → ``log1p`` → ch0 ``L / log1p(100)``, ch1 ``clip(L / log1p(9), 0, 1)``,
    ch2 ``(L - min) / (max - min)`` over all pixels (zeros when flat), each then ``(x - mean) / std``.
    """
    n, h, w = t.shape
    p = h * w
    out = torch.empty((n, 3, p), dtype=torch.float32)
    out_np = out.numpy()
    src = t.reshape(n, p)
    pieces = _pieces(p)
    for i in range(n):
        log_t = out[i, 2]  # the min-max channel's slot holds L until its second pass
        log_np, c0, c1 = out_np[i, 2], out_np[i, 0], out_np[i, 1]
        lo, hi = np.float32(np.inf), np.float32(-np.inf)
        for s in pieces:
            torch.nan_to_num(src[i, s], nan=0.0, posinf=0.0, neginf=0.0, out=log_t[s])
            log_t[s].clamp_(min=0.0, max=_DEFM_MAX_DEPTH).log1p_()
            lg = log_np[s]
            _normalize(np.divide(lg, _LOG1P_100, out=c0[s]), 0, mean_std)
            x1 = np.divide(lg, _LOG1P_9, out=c1[s])
            _normalize(np.clip(x1, _ZERO, _ONE, out=x1), 1, mean_std)
            lo, hi = min(lo, lg.min()), max(hi, lg.max())
        if lo == 0 and log_np.view(np.int32).min() == np.iinfo(np.int32).min:
            # numpy and torch may disagree on which zero is the minimum when +0.0 and -0.0 both occur, and the sign
            # reaches L - min: torch's own min decides, as in the release
            lo = np.float32(log_t.view(1, -1).min(dim=1)[0].item())  # the release's reduction
        span = np.float32(hi - lo)
        for s in pieces:
            x2 = log_np[s]
            if span > 0:
                np.divide(np.subtract(x2, lo, out=x2), span, out=x2)
            else:
                x2.fill(0.0)  # the release gives a flat image zeros
            _normalize(x2, 2, mean_std)
    return out.view(n, 3, h, w)


def paper_channels(t: torch.Tensor, mean_std: NumpyMeanStd) -> torch.Tensor | None:
    """(N,H,W) CPU float32 → (N,3,H,W): [C1 min-max over valid, C2 L / log1p(10), C3 L / log1p(100)], holes 0.

    Holes (0, negative, NaN, ±inf) become exactly +0.0 before ``log1p``, so C2 and C3 are already 0 there, and C1 is
    ``(max(L, L_min) - L_min) / span``: ``(L - L_min) / span`` on valid pixels and +0.0 on holes. Every element gets
    the bits of the masked definition. Returns None for an input with depths so small that ``log1p`` could round a
    valid pixel to 0; the caller then uses the definition.
    """
    n, h, w = t.shape
    p = h * w
    out = torch.empty((n, 3, p), dtype=torch.float32)
    out_np = out.numpy()
    src = t.reshape(n, p)
    pieces = _pieces(p)
    scratch = np.empty(min(p, PIECE), np.uint32)
    for i in range(n):
        log_t = out[i, 0]  # C1's slot holds L until C1's second pass
        log_np, c2, c3 = out_np[i, 0], out_np[i, 1], out_np[i, 2]
        lo, hi = np.float32(np.inf), np.float32(-np.inf)
        for s in pieces:
            torch.nan_to_num(src[i, s], nan=0.0, posinf=0.0, neginf=0.0, out=log_t[s])
            log_t[s].clamp_(min=0.0).abs_()  # abs: a -0.0 input becomes +0.0 like every other hole
            lg = log_np[s]
            if min_positive(lg, scratch) < SMALLEST_SAFE_DEPTH:
                return None
            log_t[s].log1p_()  # now every valid pixel is > 0 and every hole +0.0
            _normalize(np.divide(lg, _LOG1P_10, out=c2[s]), 1, mean_std)
            _normalize(np.divide(lg, _LOG1P_100, out=c3[s]), 2, mean_std)
            lo, hi = min(lo, min_positive(lg, scratch)), max(hi, lg.max())
        ok = bool(np.isfinite(lo) and hi > lo)  # else no valid pixel or a flat image: C1 = 0
        span = np.float32(hi - lo) if ok else _ONE
        for s in pieces:
            x1 = log_np[s]
            if ok:
                np.divide(np.subtract(np.maximum(x1, lo, out=x1), lo, out=x1), span, out=x1)
            else:
                x1.fill(0.0)
            _normalize(x1, 0, mean_std)
    return out.view(n, 3, h, w)
