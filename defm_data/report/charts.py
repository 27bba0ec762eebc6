"""Charts as inline SVG: histograms (linear or log x axis) and horizontal share bars. Vector, so they print sharp;
text, so they are searchable; no script."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .html import esc, num

#: series colours (Okabe–Ito: distinguishable with the common colour-vision deficiencies)
PALETTE = ("#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#F0E442", "#000000")
_W, _H = 420, 220
_L, _R, _T, _B = 52, 12, 40, 40


def _log_ticks(lo: float, hi: float) -> list[float]:
    a, b = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    return [10.0 ** e for e in range(a, b + 1) if lo <= 10.0 ** e <= hi]


def _linear_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


def histogram(edges: Sequence[float], series: Sequence[tuple[str, np.ndarray]], *, title: str, x_label: str,
              log_x: bool = False, normalise: bool = True, width: int = _W, height: int = _H) -> str:
    """Step histograms of ``series`` (label, counts per bin) over shared bin ``edges``; each series as a
    fraction of its own total when ``normalise``. Bins outside the non-empty range are trimmed (log axis)."""
    edges = np.asarray(edges, np.float64)
    counts = [np.asarray(c, np.float64) for _, c in series]
    nonzero = np.flatnonzero(np.sum(counts, axis=0) > 0) if counts else np.zeros(0, int)
    lo_i, hi_i = (int(nonzero[0]), int(nonzero[-1]) + 1) if len(nonzero) else (0, len(edges) - 1)
    if log_x:  # show at least one decade around the data
        while hi_i - lo_i < 8 and (lo_i > 0 or hi_i < len(edges) - 1):
            lo_i, hi_i = max(lo_i - 1, 0), min(hi_i + 1, len(edges) - 1)
    else:
        lo_i, hi_i = 0, len(edges) - 1
    e = edges[lo_i:hi_i + 1]
    fx = (lambda v: math.log10(v)) if log_x else (lambda v: v)
    x0, x1 = fx(e[0]), fx(e[-1])
    pw, ph = width - _L - _R, height - _T - _B

    def sx(v: float) -> float:
        return _L + (fx(v) - x0) / (x1 - x0 or 1) * pw

    ys = [(c / c.sum() if normalise and c.sum() else c)[lo_i:hi_i] for c in counts]
    top = max([float(y.max()) for y in ys if y.size] + [1e-12])

    def sy(v: float) -> float:
        return _T + ph - v / top * ph

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="{esc(title)}">',
             f'<text x="{_L}" y="15" font-weight="600">{esc(title)}</text>']
    ticks = _log_ticks(e[0], e[-1]) if log_x else _linear_ticks(e[0], e[-1])
    for t in ticks:
        x = sx(t)
        parts.append(f'<line x1="{x:.1f}" y1="{_T}" x2="{x:.1f}" y2="{_T + ph}" stroke="#d5dae0"/>'
                     f'<text x="{x:.1f}" y="{_T + ph + 14}" text-anchor="middle">{t:g}</text>')
    for frac in (0.0, 0.5, 1.0):
        y = sy(top * frac)
        parts.append(f'<text x="{_L - 5}" y="{y + 4:.1f}" text-anchor="end">'
                     f'{num(top * frac * (100 if normalise else 1), 2)}{"%" if normalise else ""}</text>')
    parts.append(f'<line x1="{_L}" y1="{_T + ph}" x2="{_L + pw}" y2="{_T + ph}" stroke="#5b6673"/>'
                 f'<text x="{_L + pw / 2:.1f}" y="{height - 6}" text-anchor="middle">{esc(x_label)}</text>')
    for k, ((label, _), y) in enumerate(zip(series, ys)):
        colour = PALETTE[k % len(PALETTE)]
        pts = [f"{sx(e[0]):.1f},{sy(0):.1f}"]
        for i, v in enumerate(y):
            pts += [f"{sx(e[i]):.1f},{sy(v):.1f}", f"{sx(e[i + 1]):.1f},{sy(v):.1f}"]
        pts.append(f"{sx(e[-1]):.1f},{sy(0):.1f}")
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.6" points="{" ".join(pts)}"/>')
        if len(series) > 1:  # the key on one line under the title, out of the data's way
            lx = _L + k * (pw // min(len(series), 4))
            parts.append(f'<rect x="{lx}" y="22" width="10" height="10" fill="{colour}"/>'
                         f'<text x="{lx + 14}" y="31">{esc(label[:24])}</text>')
    parts.append("</svg>")
    return "".join(parts)


def share_bars(rows: Sequence[tuple[str, float, float]], *, title: str, labels: tuple[str, str]) -> str:
    """Two horizontal bars per row (``name, a, b`` as fractions of 1): e.g. the weight's share beside the share
    of an epoch the stream's quotas give."""
    row_h, bar_h = 30, 10
    width = 560
    name_w = 150
    pw = width - name_w - 70
    height = 40 + row_h * len(rows) + 16
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" role="img" aria-label="{esc(title)}">',
             f'<text x="8" y="15" font-weight="600">{esc(title)}</text>']
    for k, lab in enumerate(labels):
        parts.append(f'<rect x="{name_w + 190 * k}" y="22" width="10" height="10" fill="{PALETTE[k]}"/>'
                     f'<text x="{name_w + 14 + 190 * k}" y="31">{esc(lab)}</text>')
    for i, (name, a, b) in enumerate(rows):
        y = 42 + row_h * i
        parts.append(f'<text x="{name_w - 8}" y="{y + 13}" text-anchor="end">{esc(name)}</text>')
        for k, v in enumerate((a, b)):
            w = max(0.0, min(1.0, v)) * pw
            parts.append(f'<rect x="{name_w}" y="{y + k * (bar_h + 2)}" width="{w:.1f}" height="{bar_h}" '
                         f'fill="{PALETTE[k]}"/><text x="{name_w + w + 4:.1f}" y="{y + k * (bar_h + 2) + 9}">'
                         f'{100 * v:.1f}%</text>')
    parts.append("</svg>")
    return "".join(parts)
