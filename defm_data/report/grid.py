"""The sample grid of a source: its chosen frames in one perceptual colour map over one depth range (so the
colour bar in metres holds for every tile), holes in a colour of their own, each tile with its key and origin.

A frame that does not decode is a tile of its own saying why: the grid shows the gap and the report counts it.
"""
from __future__ import annotations

import json
from typing import Any, Sequence

import cv2
import numpy as np

from ..format.projection import is_range_image
from ..sets.preview import HOLE_GREY, PERCEPTUAL, colorbar, colorbar_position, colorize, fold_strips
from .html import esc, img, num, percent, png_uri
from .samples import SampleView

#: the longest side a tile is stored at (the page scales it; smaller frames keep their own pixels)
TILE_PX = 256
_POOL = 1 << 20  # valid pixels pooled over a grid for its colour range


def shared_range(depths: Sequence[np.ndarray]) -> tuple[float, float] | None:
    """The 1st–99th percentile of valid depth pooled over the frames (each thinned to its share of ``_POOL``)."""
    pools = []
    for d in depths:
        v = d[d > 0]
        step = max(1, v.size * len(depths) // _POOL)
        pools.append(v[::step])
    v = np.concatenate(pools) if pools else np.zeros(0, np.float32)
    if not v.size:
        return None
    lo, hi = (float(x) for x in np.percentile(v, [1, 99]))
    return (lo, hi) if hi > lo else (lo * 0.9, lo * 1.1 + 1e-3)


def tile_image(depth: np.ndarray, lo: float, hi: float, meta: dict[str, Any] | None = None) -> np.ndarray:
    """A sample's tile, at most ``TILE_PX`` on its long side; a LiDAR range image folded into strips first (as
    ``preview`` draws it), so a 64 x 2048 scan is not shown 8 pixels tall."""
    image = colorize(depth, lo=lo, hi=hi, cmap=PERCEPTUAL, hole=HOLE_GREY)
    if meta is not None and is_range_image(meta):
        image = fold_strips(image)
    h, w = image.shape[:2]
    scale = min(1.0, TILE_PX / max(h, w))
    if scale < 1.0:  # nearest: a hole never blends into its neighbours
        image = cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))),
                           interpolation=cv2.INTER_NEAREST)
    return image


def origin_text(origin: Any) -> str:
    """An origin record as one line: its path, or the bag, topic and stamp."""
    if not isinstance(origin, dict):
        return json.dumps(origin)[:200]
    if "path" in origin and len(origin) == 1:
        return str(origin["path"])
    return ", ".join(f"{k} {v}" for k, v in origin.items())[:300]


def _ticks(lo: float, hi: float, min_gap: float = 0.09) -> list[float]:
    """Depths for the colour bar's labels: its ends and the 1-2-5 steps between, none closer than ``min_gap`` of
    the bar to another."""
    steps = [m * 10.0 ** e for e in range(int(np.floor(np.log10(lo))), int(np.ceil(np.log10(hi))) + 1)
             for m in (1, 2, 5)]
    ticks = [lo, hi]
    for t in steps:
        x = colorbar_position(t, lo, hi)
        if lo < t < hi and all(abs(x - colorbar_position(u, lo, hi)) >= min_gap for u in ticks):
            ticks.append(t)
    return sorted(ticks)


def legend(lo: float, hi: float) -> str:
    """The colour bar in metres (log scale; near is bright) and the hole colour's key."""
    bar = colorbar(lo, hi, length=320, thickness=1, cmap=PERCEPTUAL)
    def tick(t: float) -> str:
        x = colorbar_position(t, lo, hi)  # the end labels sit inside the bar's ends
        shift = "translateX(0)" if x < 0.02 else "translateX(-100%)" if x > 0.98 else "translateX(-50%)"
        return f'<span style="left:{100 * x:.1f}%;transform:{shift}">{num(t, 2)}</span>'

    spans = "".join(tick(t) for t in _ticks(lo, hi))
    grey = "#%02x%02x%02x" % HOLE_GREY[::-1]
    return (f'<div class="legend"><div><div class="bar">{img(png_uri(bar), f"colour bar {lo:.3g}-{hi:.3g} m")}'
            f'<div class="ticks">{spans}</div></div><div class="note">depth in metres, log scale '
            f'(the 1st-99th percentile of these frames\' valid depth; beyond it, the end colours)</div></div>'
            f'<div><span class="swatch" style="background:{grey}"></span> hole (no depth)</div></div>')


def _caption(v: SampleView) -> str:
    m = v.meta or {}
    lab = (m.get("labels") or {}).get("class_name") if isinstance(m.get("labels"), dict) else None
    parts = [f'<span class="key">{esc(v.row.key)}</span>',
             f'<br>{esc(origin_text(m.get("origin")))}']
    if v.ok:
        parts.append(f'<br>{m.get("width")}×{m.get("height")}, {num(m.get("depth_min"))}–{num(m.get("depth_max"))} m, '
                     f'valid {percent(float(m.get("valid_fraction", 0)))}' + (f", {esc(lab)}" if lab else ""))
    return "<figcaption>" + "".join(parts) + "</figcaption>"


def grid_html(views: Sequence[SampleView], source: str) -> tuple[str, int]:
    """The grid of a source's decoded samples (with legend) and the number of tiles that failed."""
    good = [v for v in views if v.ok and v.depth is not None]
    rng = shared_range([v.depth for v in good])  # type: ignore[misc]
    tiles, gaps = [], 0
    for v in views:
        if v.ok and v.depth is not None:
            lo, hi = rng if rng else (1.0, 2.0)
            tiles.append(f'<figure data-key="{esc(v.row.key)}">'
                         f'{img(png_uri(tile_image(v.depth, lo, hi, v.meta)), f"depth of {v.row.key}")}{_caption(v)}</figure>')
        else:
            gaps += 1
            tiles.append(f'<figure class="failed" data-key="{esc(v.row.key)}"><div class="gap">does not decode: '
                         f'{esc(v.reason)}<br>{esc((v.problem or "")[:240])}</div>{_caption(v)}</figure>')
    if not views:
        return '<p class="note">no samples to draw</p>', 0
    head = legend(*rng) if rng else '<p class="note">no valid depth in these frames: every pixel is a hole</p>'
    return head + f'<div class="grid" data-source="{esc(source)}">' + "".join(tiles) + "</div>", gaps
