"""``defm-data report``: one self-contained HTML file about a set or a mixture (see the package docstring)."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .. import storage
from ..stream.tario import ShardFiles
from ..util import atomic_write_text
from .gather import ReportError, SourceFacts, find_rows, gather, input_root
from .inputs import InputPicture, input_picture
from .page import SelectionView, SourceView, render
from .samples import SampleView, read_samples, summarise
from .selection import read_selection
from .stats_file import load_stats

DEFAULT_SAMPLES = 16
#: records read per source (their sensor, intrinsics and depth type); the grid's samples are the first of them
DEFAULT_RECORDS = 256


@dataclass
class ReportSummary:
    out: Path
    sources: int
    samples: int  # samples of every source, from the manifests
    grid: int  # samples decoded for the grids
    undecodable: int  # of those, how many did not decode (shown as gaps)
    unreadable_records: int  # records of the seeded choice that could not be read
    bytes: int  # size of the HTML file
    seconds: float


def check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a folder or a file other than an HTML page (a report never overwrites a
    manifest, an index or anything else that happens to sit at that name)."""
    if storage.is_remote(str(out)):
        raise ReportError(f"{out}: the report is written to a local file (open it in a browser from there)")
    if out.is_dir():
        raise ReportError(f"{out}: is a folder; --out names the HTML file to write")
    if out.exists() or out.is_symlink():
        try:
            head = out.read_bytes()[:64] if out.is_file() and not out.is_symlink() else b""
        except OSError:
            head = b""
        if not head.lstrip().lower().startswith(b"<!doctype html"):
            raise ReportError(f"{out}: exists and is not an HTML page; choose another --out or remove it")


def _skip_pictures(f: SourceFacts) -> dict[str, list[tuple[str, InputPicture]]]:
    roots = [input_root(s) for s in f.sets]
    out: dict[str, list[tuple[str, InputPicture]]] = {}
    for reason, v in f.skipped.items():
        for ex in v["examples"]:
            pics = [input_picture(r, ex) for r in roots if r is not None] or [input_picture(None, ex)]
            out.setdefault(reason, []).append((ex, next((p for p in pics if p.uri), pics[0])))
    return out


def _selection_samples(sel: Any, sources: list[SourceFacts], files: ShardFiles) -> dict[tuple[str, str], SampleView]:
    wanted: dict[str, set[str]] = {}
    for ex in sel.pairs + [ex for examples in sel.examples.values() for ex in examples]:
        wanted.setdefault(ex.source, set()).add(ex.key)
        if ex.duplicate_of:
            wanted.setdefault(ex.duplicate_of_source or ex.source, set()).add(ex.duplicate_of)
    for g in sel.galleries:
        for s, k, _ in g.members:
            wanted.setdefault(s, set()).add(k)
    out: dict[tuple[str, str], SampleView] = {}
    for f in sources:
        rows = find_rows(f, wanted.get(f.name, set()))
        for v in read_samples(rows.values(), decode=len(rows), files=files):
            out[(f.name, v.row.key)] = v
    return out


def build_report(target: Any, out: str | os.PathLike, *, selection: str | os.PathLike | None = None,
                 stats: str | os.PathLike | None = None, samples: int = DEFAULT_SAMPLES,
                 records: int = DEFAULT_RECORDS, seed: int = 0, progress: bool = True,
                 title: str | None = None) -> ReportSummary:
    """Write the report of ``target`` (a set, its manifest, a mixture YAML or dict, or their URLs) to ``out``;
    ``title`` names it (default: the target)."""
    t0 = time.perf_counter()
    if samples < 0 or records < 0:
        raise ReportError(f"--samples and --records must be >= 0, got {samples} and {records}")
    out = Path(out)
    check_out(out)
    stats_data = load_stats(stats) if stats is not None else None
    inp = gather(target, choose=max(samples, records), seed=seed, progress=progress)
    if title:
        inp.target = title
    sel = read_selection(selection, inp.sources, seed=seed) if selection is not None else None
    from tqdm import tqdm

    files = ShardFiles()
    # a shard the cache holds must be the one the manifest records (a set replaced under the same URLs)
    files.expect({str(storage.join(st.path, sh["path"])): (str(sh["sha256"]), int(sh["bytes"]))
                  for f in inp.sources for st in f.sets if storage.is_remote(str(st.path))
                  for sh in st.manifest["shards"]})
    views = []
    for f in tqdm(inp.sources, desc="report: samples", unit="source", disable=not progress):
        read = list(read_samples(f.chosen, decode=samples, files=files))
        views.append(SourceView(f, read[:samples], summarise(read), _skip_pictures(f)))
    sel_view = SelectionView(sel, _selection_samples(sel, inp.sources, files)) if sel is not None else None
    html, gaps = render(inp, views, stats=stats_data, selection=sel_view, seed=seed)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out, html, tmp_name=f".{out.name}.part")
    except OSError as e:
        raise ReportError(f"{out}: cannot write ({e.strerror or e})") from e
    files.close()
    return ReportSummary(out, len(inp.sources), sum(f.num_samples for f in inp.sources), sum(len(v.grid) for v in views),
                         gaps, sum(v.records.failed for v in views), len(html.encode()), time.perf_counter() - t0)
