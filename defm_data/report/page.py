"""The report page: every section assembled from the gathered numbers, the read samples, and the optional stats
and selection. Pure formatting; nothing here reads a file."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .. import __version__
from ..format.manifest import FORMAT_VERSION
from ..sets.stats import hist_edges
from . import charts
from .gather import QUANTILES, SUMMARY_COLUMNS, ReportInputs, SourceFacts
from .grid import grid_html, origin_text, shared_range, tile_image
from .html import count, esc, field as data_cell, img, num, page, percent, png_uri, size_bytes, table
from .inputs import InputPicture
from .samples import RecordSummary, SampleView
from .selection import SelectionFacts

_Q_NAMES = {0.0: "min", 0.01: "p1", 0.05: "p5", 0.5: "median", 0.95: "p95", 0.99: "p99", 1.0: "max"}
_COLUMN_NAMES = {"valid_fraction": "valid fraction", "depth_min": "depth min [m]",
                 "depth_median": "depth median [m]", "depth_max": "depth max [m]"}


@dataclass
class SourceView:
    """A source's facts with what was read of its samples."""

    facts: SourceFacts
    grid: list[SampleView]
    records: RecordSummary
    pictures: dict[str, list[tuple[str, InputPicture]]] = field(default_factory=dict)  # skip reason → examples


@dataclass
class SelectionView:
    facts: SelectionFacts
    samples: dict[tuple[str, str], SampleView]  # (source, key) → the decoded sample


def _anchor(name: str) -> str:
    return "src-" + "".join(c if c.isalnum() else "-" for c in name)


def _json(v: Any) -> str:
    text = json.dumps(v, sort_keys=True, default=str)
    return f"<code>{esc(text if len(text) < 600 else text[:600] + '…')}</code>"


# ------------------------------------------------------------------------------------------------- overview

def overview(inp: ReportInputs) -> str:
    n = sum(s.num_samples for s in inp.sources)
    shards = sum(s.num_shards for s in inp.sources)
    nbytes = sum(s.total_bytes for s in inp.sources)
    sets = [st for s in inp.sources for st in s.sets]
    versions = sorted({str(st.manifest.get("tool_version")) for st in sets})
    formats = sorted({str(st.manifest.get("format_version")) for st in sets})
    rows = [("sources", data_cell("num_sources", count(len(inp.sources)))),
            ("samples", data_cell("num_samples", count(n))),
            ("shards", data_cell("num_shards", count(shards))),
            ("bytes", data_cell("total_bytes", f"{count(nbytes)} ({size_bytes(nbytes)})")),
            ("sets", data_cell("num_sets", count(len(sets)))),
            ("format versions", esc(", ".join(formats)) + f' <span class="note">(this tool reads up to '
                                                          f'{FORMAT_VERSION})</span>'),
            ("made by defm-data", esc(", ".join(versions)))]
    if inp.is_mixture:
        rows.append(("samples per epoch", data_cell("epoch_samples", count(inp.epoch_samples))
                     if inp.epoch_samples is not None else '<td class="bad">the stream refuses this mixture</td>'))
    out = ['<section id="overview"><h2>Overview</h2>', table(None, rows, cls="kv")]
    set_rows = []
    for s in inp.sources:
        for st in s.sets:
            m = st.manifest
            how = {k: m[k] for k in ("converter_kind", "input", "num_inputs", "storage") if k in m}
            set_rows.append([esc(s.name), f'<span class="mono">{esc(st.location)}</span>',
                             data_cell("set_samples", count(m["num_samples"]), source=s.name),
                             count(len(m["shards"])), size_bytes(sum(int(sh["bytes"]) for sh in m["shards"])),
                             esc(m.get("created", "?")), esc(m.get("tool_version", "?"))])
            made = (f'converter {esc(m.get("source", ""))} {_json(m.get("options", {}))}'
                    + (f'<br>curation {_json(m["curation_options"])}' if m.get("curation_options") else "")
                    + (f"<br>{_json(how)}" if how else ""))
            set_rows.append([f'<td colspan="7" class="made">{made}</td>'])
    out.append("<h3>Sets, and how each was made</h3>")
    out.append(table(["source", "set", "samples", "shards", "bytes", "created (UTC)", "tool"], set_rows, cls="sets"))
    return "\n".join(out) + "</section>"


def mixture_section(inp: ReportInputs) -> str:
    mx = inp.mixture
    out = ['<h2 id="mixture">Mixture: weights and what an epoch holds</h2>',
           f'<p>{esc(inp.target)}: seed {mx.seed}, '
           + (f"epoch_samples {count(mx.epoch_samples)}" if mx.epoch_samples is not None
              else "one natural pass per epoch (epoch_samples not set)") + ". Quotas are the stream's own plan "
           "(largest remainder over the weights, caps by water-filling, repeats fixed); a pass is one reading of "
           "every sample of the source.</p>"]
    if inp.plan_problem:
        out.append(f'<p class="bad">The stream refuses this mixture: {esc(inp.plan_problem)}</p>')
    wsum = sum(s.weight or 0 for s in inp.sources)
    epoch = inp.epoch_samples or 0
    rows, bars = [], []
    for s in inp.sources:
        w_share = (s.weight or 0) / wsum if s.weight is not None and wsum else None
        share = s.quota / epoch if s.quota is not None and epoch else None
        spec = (f"weight {num(s.weight)}" if s.weight is not None else f"repeat {num(s.repeat)}") + \
            (f", cap {count(s.cap)}" if s.cap is not None else "")
        rows.append([f'<a href="#{_anchor(s.name)}">{esc(s.name)}</a>', esc(spec),
                     percent(w_share) if w_share is not None else "–",
                     data_cell("source_samples", count(s.num_samples), source=s.name),
                     data_cell("quota", count(s.quota), source=s.name) if s.quota is not None else "–",
                     percent(share) if share is not None else "–",
                     f"{s.quota / s.num_samples:.3f}" if s.quota is not None and s.num_samples else "–"])
        bars.append((s.name, w_share or 0.0, share or 0.0))
    out.append(table(["source", "given", "weight's share", "samples", "quota per epoch", "share of the epoch",
                      "passes per epoch"], rows))
    if epoch:
        out.append('<div class="charts">' + charts.share_bars(bars, title="weights and the epoch they give",
                                                             labels=("weight's share", "share of the epoch")) + "</div>")
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------- sources

def _quantile_table(f: SourceFacts) -> str:
    rows = []
    for c in SUMMARY_COLUMNS:
        qs = f.quantiles.get(c, [])
        rows.append([esc(_COLUMN_NAMES[c])] + [data_cell(f"{c}.{_Q_NAMES[q]}", num(v), source=f.name)
                                                for q, v in zip(QUANTILES, qs)]
                    + [count(f.missing.get(c, 0))])
    return table(["per sample, over every sample"] + [_Q_NAMES[q] for q in QUANTILES] + ["missing"], rows)


def _resolutions(f: SourceFacts) -> str:
    top = f.resolutions.most_common(4)
    text = ", ".join(f"{w}×{h} ({count(n)})" for (w, h), n in top)
    rest = sum(f.resolutions.values()) - sum(n for _, n in top) + f.other_resolutions
    if rest:
        text += f", {count(rest)} in {len(f.resolutions) - len(top) + (1 if f.other_resolutions else 0)} other sizes"
    return esc(text or "–")


def _records_rows(r: RecordSummary) -> list[tuple[str, str]]:
    if not r.read:
        return [("sampled records", f'<span class="bad">none of {r.failed} could be read</span>')]
    sensors = ", ".join(f"{s if s is not None else 'unknown'} ({n})" for s, n in r.sensors.most_common(4))
    rows = [("sampled records", f"{r.read} read (a seeded choice)" + (f', <span class="bad">{r.failed} unreadable'
                                                                      "</span>" if r.failed else "")),
            ("sensor", esc(sensors)),
            ("intrinsics", f"{r.with_intrinsics} of {r.read}" + (
                f"; fx {num(r.fx[0], 5)}–{num(r.fx[1], 5)}, fy {num(r.fy[0], 5)}–{num(r.fy[1], 5)} px"
                if r.fx and r.fy else "")),
            ("depth type", esc(", ".join(f"{k} ({n})" for k, n in r.depth_types.most_common())))]
    proj = [(k, n) for k, n in r.projections.most_common() if k is not None]
    if proj:
        rows.append(("projection", esc(", ".join(f"{k} ({n})" for k, n in proj))))
    return rows


def _charts(f: SourceFacts) -> str:
    edges = hist_edges()
    depth = charts.histogram(edges, [(c.removeprefix("depth_"), f.depth_hist[c]) for c in SUMMARY_COLUMNS[1:]],
                             title="per-sample depth (min, median, max)", x_label="metres (log axis)", log_x=True)
    vf = charts.histogram(np.linspace(0, 1, len(f.vf_hist) + 1), [("valid fraction", f.vf_hist)],
                          title="valid fraction per sample", x_label="fraction of pixels with depth")
    notes = []
    for c, (zero, below, above) in f.depth_out_of_range.items():
        if zero or below or above:
            notes.append(f"{_COLUMN_NAMES[c]}: {count(zero)} zero, {count(below)} below {edges[0]:g} m, "
                         f"{count(above)} above {edges[-1]:g} m (not in the chart)")
    return '<div class="charts">' + depth + vf + "</div>" + (
        '<p class="note">' + "; ".join(esc(n) for n in notes) + "</p>" if notes else "")


def _reasons_table(title: str, reasons: dict[str, Any], pictures: dict[str, list[tuple[str, InputPicture]]]) -> str:
    rows = []
    for reason, v in sorted(reasons.items(), key=lambda kv: -kv[1]["count"]):
        cells = []
        for ex, pic in pictures.get(reason, [(e, None) for e in v["examples"]]):  # type: ignore[misc]
            pic_html = ""
            if pic is not None and pic.uri:
                pic_html = img(pic.uri, f"input {pic.path}", cls="thumb") + f'<div class="note">{esc(pic.note)}</div>'
            elif pic is not None:
                pic_html = f'<div class="note">{esc(pic.note)}</div>'
            shown = ex if len(ex) <= 300 else ex[:300] + "…"
            cells.append(f'<div><span class="mono">{esc(shown)}</span>{pic_html}</div>')
        rows.append([f'<span class="mono">{esc(reason)}</span>', data_cell(f"{title}.{reason}", count(v["count"])),
                     '<div class="examples">' + "".join(cells) + "</div>"])
    return table(["reason", "count", "examples"], rows)


def _curation(f: SourceFacts, pictures: dict[str, list[tuple[str, InputPicture]]]) -> str:
    dropped = f.curation.get("dropped", {}) if f.curation else {}
    out = []
    if f.skipped:
        out.append("<h4>Skipped inputs</h4>" + _reasons_table("skipped", f.skipped, pictures))
    if f.ignored:
        out.append("<h4>Passed over (not failures)</h4>" + _reasons_table("ignored", f.ignored, {}))
    if dropped:
        rows = [[f'<span class="mono">{esc(k)}</span>', data_cell(f"dropped.{k}", count(n), source=f.name)]
                for k, n in sorted(dropped.items(), key=lambda kv: -kv[1])]
        out.append(f"<h4>Curation at conversion: kept {count(f.curation.get('kept', 0))}</h4>"
                   + table(["dropped for", "count"], rows)
                   + '<p class="note">the manifest counts these decisions; their thresholds are in the set\'s '
                     "curation options (Overview)</p>")
    return "".join(out) or '<p class="note">nothing was skipped, passed over or dropped at conversion</p>'


def source_section(v: SourceView) -> tuple[str, int]:
    f = v.facts
    grid, gaps = grid_html(v.grid, f.name)
    rows = [("samples", data_cell("samples", count(f.num_samples), source=f.name)),
            ("shards", data_cell("shards", count(f.num_shards), source=f.name)),
            ("bytes", data_cell("bytes", f"{count(f.total_bytes)} ({size_bytes(f.total_bytes)}, "
                                         f"{size_bytes(f.total_bytes // max(f.num_samples, 1))} a sample)",
                                source=f.name)),
            ("index rows", data_cell("index_rows", count(f.index_rows), source=f.name)
             + ("" if f.index_rows == f.num_samples else
                f' <span class="bad">the manifests count {count(f.num_samples)}</span>')),
            ("resolutions", _resolutions(f))]
    rows += _records_rows(v.records)
    if f.splits:
        rows.append(("splits", esc(", ".join(f"{k} ({count(n)})" for k, n in sorted(f.splits.items(), key=str)))))
    if f.labels:
        labels = sorted(f.labels.items(), key=lambda kv: str(kv[0]))
        rows.append(("labels", esc(", ".join(f"{k}: {count(n)}" for k, n in labels[:40]))
                     + (f" and {len(labels) - 40} more" if len(labels) > 40 else "")))
    failed = f' <span class="bad">({gaps} of {len(v.grid)} do not decode)</span>' if gaps else ""
    html = (f'<section class="source" id="{_anchor(f.name)}" data-source="{esc(f.name)}">'
            f"<h2>Source {esc(f.name)}</h2>" + table(None, rows, cls="kv") + _quantile_table(f) + _charts(f)
            + f"<h3>{len(v.grid)} samples (a seeded choice){failed}</h3>" + grid
            + "<h3>Skipped inputs and curation decisions</h3>" + _curation(f, v.pictures)
            + "</section>")
    return html, gaps


# ------------------------------------------------------------------------------------------------- stats

def stats_section(st: dict[str, Any], source_names: Sequence[str]) -> str:
    modes = st.get("modes", {})
    rows = []
    for mode in ("pixels", "weighted"):
        if isinstance(modes.get(mode), dict):
            m = modes[mode]
            rows.append([esc(mode) + (" (top-level)" if mode == st.get("mode") else "")]
                        + [num(x, 5) for x in m.get("mean", [])] + [num(x, 5) for x in m.get("std", [])])
    for name, p in st.get("per_source", {}).items():
        rows.append([f"source {esc(name)}"] + [num(x, 5) for x in p["mean"]] + [num(x, 5) for x in p["std"]])
    out = ['<h2 id="stats">Statistics of the model input (<code>--stats</code>)</h2>',
           f'<p>preset <b>{esc(st.get("preset"))}</b>, {count(st.get("num_samples", 0))} samples, '
           f'{count(st.get("num_pixels", 0))} pixels; {esc(st.get("pixels_included", ""))}. From {esc(st.get("source", ""))}.</p>',
           table(["", "mean c0", "mean c1", "mean c2", "std c0", "std c1", "std c2"], rows)]
    missing = [s for s in source_names if s not in st.get("histograms", {})]
    extra = [s for s in st.get("histograms", {}) if s not in source_names]
    if missing or extra:
        out.append('<p class="warn">these statistics were computed for another mixture: '
                   + (f"no figures for {esc(', '.join(missing))}" if missing else "")
                   + ("; " if missing and extra else "") + (f"figures for {esc(', '.join(extra))}, which this "
                                                           "report does not show" if extra else "") + "</p>")
    hs, vfs = st.get("histograms", {}), st.get("valid_fraction", {})
    if hs:
        first = next(iter(hs.values()))
        out.append('<div class="charts">' + charts.histogram(
            first["edges_m"], [(k, np.asarray(h["counts"])) for k, h in hs.items()],
            title="depth of every valid pixel", x_label="metres (log axis)", log_x=True))
        if vfs:
            f0 = next(iter(vfs.values()))
            out.append(charts.histogram(f0["edges"], [(k, np.asarray(v["counts"])) for k, v in vfs.items()],
                                        title="valid fraction per sample", x_label="fraction of pixels with depth"))
        out.append("</div>")
    errors = st.get("errors") or {}
    if errors:
        out.append(f'<p class="bad">samples the statistics could not read: {esc(errors)}</p>')
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------- selection

def _mini(v: SampleView | None, label: str, rng: tuple[float, float] | None) -> str:
    if v is None:
        return f'<figure><div class="gap">{esc(label)}: not in this report</div></figure>'
    if not v.ok or v.depth is None:
        return f'<figure class="failed"><div class="gap">{esc(label)}: does not decode ({esc(v.reason)})</div></figure>'
    lo, hi = rng or (1.0, 2.0)
    return (f'<figure>{img(png_uri(tile_image(v.depth, lo, hi, v.meta)), f"{label} {v.row.key}")}<figcaption>{esc(label)} '
            f'<span class="key">{esc(v.row.key)}</span><br>{esc(origin_text((v.meta or {}).get("origin")))}'
            "</figcaption></figure>")


def _range_of(*views: SampleView | None) -> tuple[float, float] | None:
    return shared_range([v.depth for v in views if v is not None and v.ok and v.depth is not None])


def _pair_html(sel: SelectionView, ex: Any, reason: str) -> str:
    a = sel.samples.get((ex.source, ex.key))
    b = sel.samples.get((ex.duplicate_of_source or ex.source, ex.duplicate_of)) if ex.duplicate_of else None
    rng = _range_of(a, b)
    pair = _mini(a, f"dropped, {ex.source}", rng)
    if ex.duplicate_of:
        pair += _mini(b, f"its {'match' if reason == 'eval_leak' else 'kept twin'} "
                         f"({ex.duplicate_of_source or ex.source})", rng)
    sim = f'<div class="note">similarity {num(ex.similarity, 4)}</div>' if ex.similarity is not None else ""
    return f'<div><div class="pair">{pair}</div>{sim}</div>'


def selection_section(sel: SelectionView) -> str:
    f = sel.facts
    total_kept = sum(s["kept"] for s in f.by_source.values())
    out = ['<h2 id="selection">Curation selection (<code>--selection</code>)</h2>',
           f'<p>{esc(f.location)}: {count(f.rows)} rows of this report\'s sets, kept <span data-field="selection_kept">'
           f"{count(total_kept)}</span>, dropped {count(f.rows - total_kept)}.</p>"]
    out += [f'<p class="warn">{esc(n)}</p>' for n in f.notes]
    out.append(table(["reason", "dropped"], [[f'<span class="mono">{esc(r)}</span>',
                                              data_cell(f"selection.{r}", count(n))]
                                             for r, n in f.by_reason.most_common()]))
    reasons = [r for r, _ in f.by_reason.most_common()]
    rows = []
    for s, slot in f.by_source.items():
        rows.append([esc(s), data_cell(f"selection.{s}.total", count(slot["total"])),
                     data_cell(f"selection.{s}.kept", count(slot["kept"]))]
                    + [data_cell(f"selection.{s}.{r}", count(slot["dropped"].get(r, 0))) for r in reasons])
    out.append(table(["source", "rows", "kept"] + [esc(r) for r in reasons], rows))
    if f.pairs:
        out.append('<h3 id="selection-duplicates">Removed duplicates beside the sample each duplicates (the least '
                   'similar first: where ε decides)</h3><div class="grid pairs">')
        out += [_pair_html(sel, ex, "semantic_duplicate") for ex in f.pairs]
        out.append("</div>")
    for (src, reason), examples in sorted(f.examples.items()):
        pairs = " pairs" if any(ex.duplicate_of for ex in examples) else ""
        out.append(f'<h3>{esc(src)}: dropped for <span class="mono">{esc(reason)}</span></h3><div class="grid{pairs}">')
        out += [_pair_html(sel, ex, reason) for ex in examples]
        out.append("</div>")
    if f.galleries:
        counts = ", ".join(f"{lv}: {count(n) if n >= 0 else 'too many'}" for lv, n in f.cluster_counts.items())
        out.append(f'<h3 id="selection-clusters">The largest clusters of {esc(f.gallery_level)} (clusters per '
                   f"level: {esc(counts)})</h3>")
        for g in f.galleries:
            out.append(f'<h4>cluster {g.cluster}: {count(g.size)} samples, {count(g.kept)} kept</h4><div class="grid">')
            views = [sel.samples.get((s, k)) for s, k, _ in g.members]
            rng = _range_of(*views)
            for (s, k, kept), v in zip(g.members, views):
                out.append(_mini(v, f"{'kept' if kept else 'dropped'}, {s}", rng))
            out.append("</div>")
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------- the page

def problems(inp: ReportInputs, sources: Sequence[SourceView]) -> str:
    """What a reader should see first: every gap the report found, with a link to where it shows."""
    found = []
    if inp.plan_problem:
        found.append(f'<a href="#mixture">the mixture</a>: the stream refuses it ({esc(inp.plan_problem)})')
    for v in sources:
        f, link = v.facts, f'<a href="#{_anchor(v.facts.name)}">{esc(v.facts.name)}</a>'
        bad = sum(1 for s in v.grid if not s.ok)
        if bad:
            found.append(f"{link}: {bad} of the {len(v.grid)} drawn samples do not decode")
        if v.records.failed:
            found.append(f"{link}: {v.records.failed} of the sampled records cannot be read")
        if f.index_rows != f.num_samples:
            found.append(f"{link}: {count(f.index_rows)} index rows for {count(f.num_samples)} samples")
        missing = sum(f.missing.values())
        if missing:
            found.append(f"{link}: {count(missing)} missing (null or NaN) summary values in the index")
    if not found:
        return ""
    return ('<section id="problems"><h2 class="bad">Problems found</h2><ul>'
            + "".join(f"<li>{x}</li>" for x in found) + "</ul></section>")


def render(inp: ReportInputs, sources: Sequence[SourceView], *, stats: dict[str, Any] | None = None,
           selection: SelectionView | None = None, seed: int = 0) -> tuple[str, int]:
    """The whole page, and how many grid samples did not decode."""
    nav = ['<a href="#overview">Overview</a>'] + (['<a href="#mixture">Mixture</a>'] if inp.is_mixture else [])
    nav += [f'<a href="#{_anchor(v.facts.name)}">Source {esc(v.facts.name)}</a>' for v in sources]
    nav += (['<a href="#stats">Statistics</a>'] if stats else []) + (['<a href="#selection">Selection</a>']
                                                                    if selection else [])
    body = [f"<header><h1>defm-data report: {esc(inp.target)}</h1>"
            f'<p class="muted">made by defm-data {esc(__version__)} from the manifests and Parquet indexes '
            f"(every sample); the pictures decode a seeded choice of samples (seed {seed}).</p></header>",
            "<nav><ul>" + "".join(f"<li>{n}</li>" for n in nav) + "</ul></nav>", problems(inp, sources), overview(inp)]
    if inp.is_mixture:
        body.append(mixture_section(inp))
    gaps = 0
    for v in sources:
        html, g = source_section(v)
        body.append(html)
        gaps += g
    if stats:
        body.append(stats_section(stats, [v.facts.name for v in sources]))
    if selection:
        body.append(selection_section(selection))
    return page(f"defm-data report: {inp.target}", "\n".join(body)), gaps
