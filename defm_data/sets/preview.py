"""Pictures of a set: the colour mapping of depth (one for every picture of a set: ``preview``, the report, PCA
images) with its colour bar, and a colour-mapped depth grid (holes black) with each tile's key, range and label.

A LiDAR range image (64 x 2048: a 256-pixel tile would show it 8 pixels tall) is drawn folded: its revolution cut
into 2, 4 or 8 strips of equal azimuth, stacked top to bottom (the strip nearest to square) with a grey line
between strips.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from ..errors import DefmError
from ..format.projection import is_range_image


class PreviewError(DefmError, ValueError):
    """Nothing to draw, or the picture cannot be written."""


#: the report's colour map: perceptually uniform, near bright and far dark, with holes in a grey viridis never takes
PERCEPTUAL = cv2.COLORMAP_VIRIDIS
HOLE_GREY = (128, 128, 128)


def depth_range(depth: np.ndarray) -> tuple[float, float] | None:
    """The 1st and 99th percentile of the valid depth (the default colour range), or None without valid depth."""
    v = depth[depth > 0]
    if not v.size:
        return None
    return float(np.percentile(v, 1)), float(np.percentile(v, 99))


def _unit_position(depth: np.ndarray, lo: float, hi: float, log: bool) -> np.ndarray:
    """Where each depth falls in [lo, hi] on the colour scale, 0 (lo) to 1 (hi), clipped."""
    f = np.log if log else (lambda x: x)
    lo_c, hi_c = max(lo, 1e-3), max(hi, lo + 1e-3)
    lo_, hi_ = f(lo_c), f(hi_c)
    return (f(np.clip(depth, lo_c, hi_c)) - lo_) / max(hi_ - lo_, 1e-9)


def colorize(depth: np.ndarray, *, lo: float | None = None, hi: float | None = None, log: bool = True,
             cmap: int = cv2.COLORMAP_TURBO, hole: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """uint8 BGR image: ``cmap`` over valid depth (log-spaced by default; near is the map's high end), holes in
    ``hole``. ``lo``/``hi`` default to the frame's own 1st/99th percentile of valid depth."""
    valid = depth > 0
    out = np.empty(depth.shape + (3,), np.uint8)
    out[...] = hole
    if not valid.any():
        return out
    own = depth_range(depth)
    assert own is not None
    lo = own[0] if lo is None else lo
    hi = own[1] if hi is None else hi
    x = _unit_position(depth, lo, hi, log)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cmap)
    out[valid] = img[valid]
    return out


def fold_strips(img: np.ndarray) -> np.ndarray:
    """A wide image cut into k = 1, 2, 4 or 8 strips of equal width stacked vertically, k the one that brings the
    picture nearest to square; 2 grey rows between strips."""
    h, w = img.shape[:2]
    k = min((1, 2, 4, 8), key=lambda n: abs(np.log((w / n) / (h * n + 2 * (n - 1)))))
    if k == 1:
        return img
    sw = -(-w // k)
    out = np.full((k * h + 2 * (k - 1), sw) + img.shape[2:], 96, img.dtype)
    for i in range(k):
        part = img[:, i * sw:(i + 1) * sw]
        out[i * (h + 2):i * (h + 2) + h, :part.shape[1]] = part
    return out


def colorbar(lo: float, hi: float, *, length: int = 256, thickness: int = 12, log: bool = True,
             cmap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """A horizontal BGR bar, ``lo`` metres at the left to ``hi`` at the right, coloured exactly as
    :func:`colorize` colours those depths (the same mapping, evaluated at log- or linearly spaced depths)."""
    lo_c, hi_c = max(lo, 1e-3), max(hi, lo + 1e-3)
    depths = (np.geomspace(lo_c, hi_c, length) if log else np.linspace(lo_c, hi_c, length)).astype(np.float32)
    row = colorize(depths[None, :], lo=lo, hi=hi, log=log, cmap=cmap)
    return np.repeat(row, thickness, axis=0)


def colorbar_position(depth_m: float, lo: float, hi: float, *, log: bool = True) -> float:
    """Where ``depth_m`` sits along :func:`colorbar`, 0 (left) to 1 (right): for placing tick labels."""
    return float(_unit_position(np.asarray([depth_m], np.float64), lo, hi, log)[0])


def preview_grid(samples: Iterable[dict[str, Any]], out: str | Path, *, n: int = 16, cols: int = 4,
                 tile: int = 256) -> Path:
    tiles = []
    for s in samples:
        if len(tiles) >= n:
            break
        d = s["depth"]
        img = colorize(d)
        if is_range_image(s["meta"]):
            img = fold_strips(img)
        h, w = img.shape[:2]
        scale = tile / max(h, w)
        img = cv2.resize(img, (max(1, int(w * scale)), max(1, int(h * scale))), interpolation=cv2.INTER_NEAREST)
        canvas = np.full((tile + 34, tile, 3), 24, np.uint8)
        canvas[:img.shape[0], :img.shape[1]] = img
        m = s["meta"]
        lab = m.get("labels", {}).get("class_name", "")
        line1 = f"{s.get('source', m.get('source', ''))} {lab}"[:38]
        line2 = f"{m['depth_min']:.2f}-{m['depth_max']:.2f} m  valid {m['valid_fraction']:.0%}"
        cv2.putText(canvas, line1, (4, tile + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (230, 230, 230), 1, cv2.LINE_AA)
        cv2.putText(canvas, line2, (4, tile + 29), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (180, 180, 180), 1, cv2.LINE_AA)
        tiles.append(canvas)
    if not tiles:
        raise PreviewError(f"{out}: no samples to preview (the set is empty)")
    rows = -(-len(tiles) // cols)
    th, tw = tiles[0].shape[:2]
    grid = np.full((rows * th, min(cols, len(tiles)) * tw, 3), 0, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        grid[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = t
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        written = cv2.imwrite(str(out), grid)
    except (OSError, cv2.error) as e:
        raise PreviewError(f"{out}: could not write the image ({e})") from None
    if not written:
        raise PreviewError(f"{out}: could not write the image")
    return out
