"""The CPU kernels of :func:`defm_data.data.transforms.log1p3`: the presets' op sequences, the same bits, less time.

Five things make them fast without changing a bit:

* **blocks**: the work is done in blocks of about :data:`PIECE` elements (pieces of a large image, or several
  small images at once), so a block's input and its three output channels stay in cache while every
  operation of the sequence passes over them; only the min-max channel needs a second pass, after each image's min
  and max are known;
* **numpy arithmetic**: the divisions, clips and the ``(x - mean) / std`` normalisation are IEEE float32 operations
  with the same bits in numpy as in torch, and numpy's per-call cost is a fraction of torch's; ``nan_to_num``,
  ``clamp`` and ``log1p`` stay torch's own (numpy's ``log1p`` does not share torch's bits), and so does the paper
  preset's ``max(L, L_min)``, where numpy's ``maximum`` runs six times slower than torch's ``clamp``;
* **no needless passes**: ``nan_to_num`` runs only on blocks that hold a NaN or an infinity (it is the identity on
  the others);
* **no full-image masks**: holes are made exactly +0.0 before ``log1p`` where the preset allows it, and reductions
  skip them by bit tricks instead of ``where`` (see :func:`min_positive`);
* **fused steps**: where the install found a C compiler, every step after ``log1p`` runs in one C loop per
  channel pair (``_log1p3.c``, 8 elements at a time on AVX2 CPUs) with the same float32 operations in the same order
  as the numpy steps, which remain for installs without it; a frame then reads its log values twice instead of
  a dozen times.

A piece boundary is a multiple of 64 elements from the image's start, so every piece but an image's last fills whole
SIMD vectors and the bits cannot depend on where a piece ends (the tests cut images into pieces of 64 to 192
elements and compare every bit with the op sequences).
"""
from __future__ import annotations

import math

import numpy as np
import torch

#: elements per block, a multiple of 64: the 20-odd calls a block makes cost little beside its arithmetic, and its
#: input and 3 output channels (4 MiB) stay in cache. 640x480 took 2.16 / 1.75 ms (paper / defm) in blocks of 64 K,
#: 1.76 / 1.57 ms in blocks of 256 K, 1.62 / 1.48 ms in one block; 1920x1080 was fastest at 256 K
PIECE = 1 << 18

#: below this depth log1p could round to 0 and a valid pixel would look like a hole to :func:`min_positive`
SMALLEST_SAFE_DEPTH = np.float32(2.0 ** -60)

try:  # the element-wise steps after log1p, fused in C (_log1p3.c); built where a C compiler was found at install
    from . import _log1p3 as _fused
except ImportError:
    _fused = None

_DEFM_MAX_DEPTH = 100.0  # metres: the release's clip and far-range scale
_LOG1P_100 = np.float32(math.log1p(100.0))
_LOG1P_10 = np.float32(math.log1p(10.0))
_LOG1P_9 = np.float32(math.log1p(9.0))  # == log(10), the release's mid-range scale
_ZERO, _ONE = np.float32(0.0), np.float32(1.0)

#: float32 (3,) mean and std as numpy scalars, or None for the identity
NumpyMeanStd = tuple[tuple[np.float32, np.float32, np.float32], tuple[np.float32, np.float32, np.float32]] | None


def _blocks(n: int, p: int) -> list[tuple[slice, slice]]:
    """(images, pixels) of each block of about :data:`PIECE` elements: pieces of an image when images are large,
    several whole images when they are small (so that small images do not pay the per-call cost one by one)."""
    if p >= PIECE:
        return [(slice(i, i + 1), slice(a, min(a + PIECE, p))) for i in range(n) for a in range(0, p, PIECE)]
    group = PIECE // p
    return [(slice(i, min(i + group, n)), slice(0, p)) for i in range(0, n, group)]


def _all_finite(a: np.ndarray) -> bool:
    """Whether a block holds no NaN and no ±inf: two SIMD reductions (NaN propagates through both), much cheaper
    than the ``nan_to_num`` pass that such a block can skip, since ``nan_to_num`` is the identity on it."""
    return bool(np.isfinite(a.min()) and np.isfinite(a.max()))


def _normalize(x: np.ndarray, c: int, mean_std: NumpyMeanStd) -> None:
    """Channel ``c`` in place, in torchvision Normalize's order of operations (subtract, then divide)."""
    if mean_std is not None:
        np.subtract(x, mean_std[0][c], out=x)
        np.divide(x, mean_std[1][c], out=x)


def _fused_norm(mean_std: NumpyMeanStd) -> tuple[tuple[np.float32, ...], tuple[np.float32, ...], bool]:
    """(means, stds, normalize) as the fused C steps take them."""
    if mean_std is None:
        return (_ZERO,) * 3, (_ONE,) * 3, False
    return mean_std[0], mean_std[1], True


def min_positive(a: np.ndarray, scratch: np.ndarray) -> np.ndarray:
    """Per-row minimum over the positive entries of 2-D float32 ``a`` whose other entries are +0.0; +inf if none.

    Seen as uint32, ``bits - 1`` maps +0.0 to the largest uint32 and keeps the order of every positive float, so a
    plain min skips the zeros without a mask. ``scratch``: a uint32 array of ``a``'s shape that does not overlap it.
    """
    below = np.subtract(a.view(np.uint32), np.uint32(1), out=scratch).min(axis=1)
    lo = (below + np.uint32(1)).view(np.float32)  # an all-zero row wraps round to +0.0
    return np.where(lo > 0, lo, np.float32(np.inf))


def _start(t: torch.Tensor) -> tuple[torch.Tensor, np.ndarray, torch.Tensor, np.ndarray, list[tuple[slice, slice]],
                                     np.ndarray, np.ndarray]:
    """A kernel's working set for (N,H,W) ``t``: the (N,3,H·W) output and its numpy view, the (N,H·W) source and
    its numpy view, the blocks, and each image's running min and max (+inf, -inf)."""
    n, h, w = t.shape
    out = torch.empty((n, 3, h * w), dtype=torch.float32)
    src = t.reshape(n, h * w)
    return (out, out.numpy(), src, src.numpy(), _blocks(n, h * w), np.full(n, np.inf, np.float32),
            np.full(n, -np.inf, np.float32))


def _clean_into(src: torch.Tensor, src_np: np.ndarray, dst: torch.Tensor, max_depth: float | None) -> torch.Tensor:
    """``dst = clamp(nan_to_num(src, 0, 0, 0), 0, max_depth)``, the release's first two steps; ``nan_to_num`` runs
    only on a block that holds a NaN or an infinity, being the identity on the others."""
    if _all_finite(src_np):
        return torch.clamp(src, min=0.0, max=max_depth, out=dst)
    return torch.nan_to_num(src, nan=0.0, posinf=0.0, neginf=0.0, out=dst).clamp_(min=0.0, max=max_depth)


def defm_channels(t: torch.Tensor, mean_std: NumpyMeanStd) -> torch.Tensor:
    """(N,H,W) CPU float32 → (N,3,H,W): the release's op sequence, element for element.

    ``nan_to_num`` → ``clamp(0, 100)`` → ``log1p`` → ch0 ``L / log1p(100)``, ch1 ``clip(L / log1p(9), 0, 1)``,
    ch2 ``(L - min) / (max - min)`` over all pixels (zeros when flat), each then ``(x - mean) / std``.
    """
    out, out_np, src, src_np, blocks, lo, hi = _start(t)
    m, s, norm = _fused_norm(mean_std)
    for im, px in blocks:
        log_t = out[im, 2, px]  # the min-max channel's slot holds L until its second pass
        _clean_into(src[im, px], src_np[im, px], log_t, _DEFM_MAX_DEPTH).log1p_()
        if _fused is not None:
            for i in range(im.start, im.stop):
                a, b = _fused.defm_logs(out_np[i, 2, px], out_np[i, 0, px], out_np[i, 1, px], _LOG1P_100, _LOG1P_9,
                                        m[0], s[0], m[1], s[1], norm)
                lo[i], hi[i] = min(lo[i], a), max(hi[i], b)
            continue
        lg, c0, c1 = out_np[im, 2, px], out_np[im, 0, px], out_np[im, 1, px]
        _normalize(np.divide(lg, _LOG1P_100, out=c0), 0, mean_std)
        _normalize(np.clip(np.divide(lg, _LOG1P_9, out=c1), _ZERO, _ONE, out=c1), 1, mean_std)
        np.minimum(lo[im], lg.min(axis=1), out=lo[im])
        np.maximum(hi[im], lg.max(axis=1), out=hi[im])
    for i in np.flatnonzero(lo == 0):
        if out_np[i, 2].view(np.int32).min() == np.iinfo(np.int32).min:
            # numpy and torch may disagree on which zero is the minimum when +0.0 and -0.0 both occur, and the sign
            # reaches L - min: the release's own reduction decides
            lo[i] = out[i, 2].view(1, -1).min(dim=1)[0].item()
    span = hi - lo
    flat = ~(span > 0)  # the release gives a flat image zeros
    lo[flat], span[flat] = 0.0, 1.0
    for im, px in blocks:
        if _fused is not None:
            for i in range(im.start, im.stop):
                _fused.min_max_channel(out_np[i, 2, px], lo[i], span[i], False, flat[i], m[2], s[2], norm)
            continue
        x2 = out_np[im, 2, px]
        np.divide(np.subtract(x2, lo[im, None], out=x2), span[im, None], out=x2)
        x2[flat[im]] = 0.0
        _normalize(x2, 2, mean_std)
    return out.view(t.shape[0], 3, *t.shape[1:])


def paper_channels(t: torch.Tensor, mean_std: NumpyMeanStd) -> torch.Tensor | None:
    """(N,H,W) CPU float32 → (N,3,H,W): [C1 min-max over valid, C2 L / log1p(10), C3 L / log1p(100)], holes 0.

    Holes (0, negative, NaN, ±inf) become exactly +0.0 before ``log1p``, so C2 and C3 are already 0 there, and C1 is
    ``(max(L, L_min) - L_min) / span``: ``(L - L_min) / span`` on valid pixels and +0.0 on holes. Every element gets
    the bits of the masked definition. Returns None for an input with depths so small that ``log1p`` could round a
    valid pixel to 0; the caller then uses the definition.
    """
    out, out_np, src, src_np, blocks, lo, hi = _start(t)
    m, s, norm = _fused_norm(mean_std)
    for im, px in blocks:
        log_t = out[im, 0, px]  # C1's slot holds L until C1's second pass
        _clean_into(src[im, px], src_np[im, px], log_t, None).abs_()  # abs: a -0.0 input becomes +0.0 like every hole
        if _fused is not None:
            if any(_fused.positive_min(out_np[i, 0, px]) < SMALLEST_SAFE_DEPTH for i in range(im.start, im.stop)):
                return None
            log_t.log1p_()
            for i in range(im.start, im.stop):
                a, b = _fused.paper_logs(out_np[i, 0, px], out_np[i, 1, px], out_np[i, 2, px], _LOG1P_10, _LOG1P_100,
                                         m[1], s[1], m[2], s[2], norm)
                lo[i], hi[i] = min(lo[i], a), max(hi[i], b)
            continue
        lg, c2, c3 = out_np[im, 0, px], out_np[im, 1, px], out_np[im, 2, px]
        # C3's slot is free until C3 is written: min_positive's scratch, so that no call allocates a block's worth
        # (a fresh buffer of that size can come from the OS and fault in page by page on every call)
        scratch = c3.view(np.uint32)
        if (min_positive(lg, scratch) < SMALLEST_SAFE_DEPTH).any():
            return None
        log_t.log1p_()  # now every valid pixel is > 0 and every hole +0.0
        np.minimum(lo[im], min_positive(lg, scratch), out=lo[im])
        np.maximum(hi[im], lg.max(axis=1), out=hi[im])
        _normalize(np.divide(lg, _LOG1P_10, out=c2), 1, mean_std)
        _normalize(np.divide(lg, _LOG1P_100, out=c3), 2, mean_std)
    ok = np.isfinite(lo) & (hi > lo)  # else no valid pixel or a flat image: C1 = 0
    span = np.where(ok, hi - lo, _ONE)
    lo[~ok] = 0.0
    lo_t = torch.from_numpy(lo)[:, None]
    for im, px in blocks:
        if _fused is not None:
            for i in range(im.start, im.stop):
                _fused.min_max_channel(out_np[i, 0, px], lo[i], span[i], True, not ok[i], m[0], s[0], norm)
            continue
        x1 = out[im, 0, px].clamp_(min=lo_t[im]).numpy()  # max(L, L_min)
        np.divide(np.subtract(x1, lo[im, None], out=x1), span[im, None], out=x1)
        x1[~ok[im]] = 0.0
        _normalize(x1, 0, mean_std)
    return out.view(t.shape[0], 3, *t.shape[1:])
