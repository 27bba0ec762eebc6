"""HTML building blocks of the report: escaping, numbers as people read them, inline images, the page itself.

The page is one file: images are ``data:`` URIs, charts inline SVG, the stylesheet inline (with a print
stylesheet), no script and no font or anything else fetched; it opens from ``file://`` with no network.
"""
from __future__ import annotations

import base64
import html as _html
import math
from typing import Any, Iterable, Sequence

import cv2
import numpy as np


def esc(text: Any) -> str:
    return _html.escape(str(text), quote=True)


def count(n: int) -> str:
    """An integer with thousands separators (``1,234,567``)."""
    return f"{int(n):,}"


def num(x: float | None, digits: int = 3) -> str:
    """A float to ``digits`` significant figures (whole numbers from ``10**digits`` up); ``–`` for none or NaN."""
    if x is None or not math.isfinite(x):
        return "–"
    a = abs(x)
    if a == 0:
        return "0"
    if a < 1e-3:
        return f"{x:.{digits - 1}e}"
    return f"{x:.0f}" if a >= 10 ** digits else f"{x:.{digits}g}"


def size_bytes(n: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} B"


def percent(x: float) -> str:
    return f"{100 * x:.1f} %"


def png_uri(bgr: np.ndarray) -> str:
    """A ``data:image/png;base64`` URI of a BGR (or grey) uint8 image."""
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:
        raise ValueError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def img(uri: str, alt: str, *, cls: str = "", width: int | None = None, height: int | None = None) -> str:
    dims = (f' width="{width}"' if width else "") + (f' height="{height}"' if height else "")
    return f'<img src="{uri}" alt="{esc(alt)}"{dims}{f" class={chr(34)}{cls}{chr(34)}" if cls else ""}>'


def table(head: Sequence[str] | None, rows: Iterable[Sequence[str]], *, cls: str = "") -> str:
    """A table from cells that are already HTML (escape text with :func:`esc` first); without ``head``, each
    row's first cell is its header (a key-value table)."""
    out = [f'<table class="{cls}">' + ("<thead><tr>" + "".join(f"<th>{h}</th>" for h in head) + "</tr></thead>"
                                      if head is not None else "") + "<tbody>"]
    for r in rows:
        cells = [c if c.startswith("<td") else f"<td>{c}</td>" for c in r]
        if head is None:
            cells[0] = f'<th scope="row">{r[0]}</th>'
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def field(name: str, text: str, **attrs: str) -> str:
    """A cell the browser test reads back: ``data-field`` names the number it shows."""
    extra = "".join(f' data-{k.replace("_", "-")}="{esc(v)}"' for k, v in attrs.items())
    return f'<td data-field="{esc(name)}"{extra}>{text}</td>'


CSS = """
:root { --fg: #1d232a; --muted: #5b6673; --line: #d5dae0; --bg: #ffffff; --panel: #f5f7f9; --accent: #2a6f97;
        --bad: #a4262c; --warn: #8a5a00; --ok: #2e7d32; }
* { box-sizing: border-box; }
html { font-family: system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", Arial, sans-serif;
       font-size: 15px; color: var(--fg); background: var(--bg); line-height: 1.45; }
body { margin: 0 auto; max-width: 1280px; padding: 1.2rem 1.6rem 3rem; }
h1 { font-size: 1.6rem; margin: 0 0 .2rem; }
h2 { font-size: 1.25rem; margin: 2rem 0 .6rem; padding-bottom: .25rem; border-bottom: 2px solid var(--line); }
h3 { font-size: 1.05rem; margin: 1.3rem 0 .5rem; }
p, li { max-width: 75rem; }
.muted, .note { color: var(--muted); }
.note { font-size: .88rem; }
code, .mono { font-family: ui-monospace, "SFMono-Regular", Menlo, Consolas, monospace; font-size: .86em; }
table { border-collapse: collapse; margin: .4rem 0 .9rem; font-size: .9rem; }
th, td { border-bottom: 1px solid var(--line); padding: .28rem .6rem; text-align: left; vertical-align: top; }
th { background: var(--panel); font-weight: 600; }
td.num, th.num, td[data-field] { font-variant-numeric: tabular-nums; }
table.kv { min-width: min(46rem, 100%); }
table.sets td { border-bottom: none; }
table.sets td.made { border-bottom: 1px solid var(--line); padding: 0 .6rem .5rem 1.6rem; color: var(--muted); }
.mono { overflow-wrap: anywhere; }
table.kv th { width: 12rem; background: none; }
nav ul { columns: 3 16rem; padding-left: 1.2rem; margin: .4rem 0; }
section.source { break-before: auto; }
.charts { display: flex; flex-wrap: wrap; gap: 1rem; }
.charts svg { background: var(--panel); border: 1px solid var(--line); }
svg text { font-family: inherit; font-size: 11px; fill: var(--fg); }
.grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(168px, 1fr)); gap: .7rem; margin: .5rem 0; }
figure { margin: 0; background: var(--panel); border: 1px solid var(--line); padding: .35rem; break-inside: avoid; }
figure img { display: block; width: 100%; height: auto; image-rendering: pixelated; background: #808080; }
figcaption { font-size: .75rem; margin-top: .3rem; overflow-wrap: anywhere; }
figcaption .key { font-family: ui-monospace, Menlo, Consolas, monospace; font-weight: 600; }
.gap { display: flex; align-items: center; justify-content: center; min-height: 120px; background: #fbeaea;
       color: var(--bad); font-size: .8rem; padding: .4rem; text-align: center; }
.legend { display: flex; align-items: flex-start; gap: 1.2rem; flex-wrap: wrap; margin: .3rem 0 .2rem; font-size: .82rem; }
.bar { position: relative; width: 320px; }
.bar img { display: block; width: 320px; height: 14px; image-rendering: auto; }
.ticks { position: relative; height: 1.1rem; }
.ticks span { position: absolute; transform: translateX(-50%); white-space: nowrap; }
.swatch { display: inline-block; width: 14px; height: 14px; vertical-align: -2px; border: 1px solid var(--line); }
.pill { display: inline-block; padding: 0 .45rem; border-radius: .7rem; background: var(--panel);
        border: 1px solid var(--line); font-size: .8rem; }
.bad { color: var(--bad); } .warn { color: var(--warn); } .ok { color: var(--ok); }
details summary { cursor: pointer; color: var(--accent); }
pre { background: var(--panel); border: 1px solid var(--line); padding: .5rem; overflow-x: auto; font-size: .78rem; }
.pair { display: grid; grid-template-columns: 1fr 1fr; gap: .3rem; }
.grid.pairs { grid-template-columns: repeat(auto-fill, minmax(330px, 1fr)); }
@media print {
  html { font-size: 10.5pt; }
  body { max-width: none; padding: 0; }
  nav, details:not([open]) > *:not(summary) { display: none; }
  h2 { break-after: avoid; }
  section.source { break-before: page; }
  .grid { grid-template-columns: repeat(4, 1fr); }
  .grid.pairs { grid-template-columns: repeat(2, 1fr); }
  figure, table, .charts svg { break-inside: avoid; }
  .charts svg, figure { background: none; }
  a { color: inherit; text-decoration: none; }
}
"""


def page(title: str, body: str) -> str:
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            # nothing may load from anywhere: images are inline, and there is no script
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
            "style-src 'unsafe-inline'\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>\n{body}\n</body></html>\n")
