"""Pictures of a set: a colour-mapped depth grid (holes black) with each tile's key, range and label.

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


def colorize(depth: np.ndarray, *, lo: float | None = None, hi: float | None = None, log: bool = True) -> np.ndarray:
    """uint8 BGR image: turbo colour map over valid depth (log-spaced by default), holes black."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    v = depth[valid]
    lo = float(np.percentile(v, 1)) if lo is None else lo
    hi = float(np.percentile(v, 99)) if hi is None else hi
    f = np.log if log else (lambda x: x)
    lo_, hi_ = f(max(lo, 1e-3)), f(max(hi, lo + 1e-3))
    x = (f(np.clip(depth, max(lo, 1e-3), max(hi, lo + 1e-3))) - lo_) / max(hi_ - lo_, 1e-9)
    img = cv2.applyColorMap((255 * (1 - x)).astype(np.uint8), cv2.COLORMAP_TURBO)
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
