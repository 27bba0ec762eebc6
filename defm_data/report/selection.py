"""What a curation selection decided (``SEL/selection.parquet`` + ``selection.json``, written by ``defm-data
curate``): counts by reason per source, examples of each reason with the sample each duplicate duplicates, and the
coarsest clusters' galleries.

Read in batches of only the columns needed, so memory does not grow with the selection: the examples are the rows
with the smallest seeded hash of their key per (source, reason); the galleries are the largest clusters of the
coarsest level (their sizes counted in a first pass, members picked the same way in a second). Unknown reasons are
shown like known ones.
"""
from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..format.documents import read_json_document
from .gather import ReportError, SeededChoice, batches, open_parquet

PARQUET, JSON_NAME = "selection.parquet", "selection.json"
_REQUIRED = ("source", "key", "keep", "reason")
_EXAMPLE_COLUMNS = ("duplicate_of", "duplicate_of_source", "similarity")
_LEVEL = re.compile(r"^cluster_l(\d+)$")
#: distinct clusters counted at the coarsest level before the galleries give up (a hostile file stays small)
MAX_CLUSTERS = 200_000


@dataclass
class Example:
    key: str
    duplicate_of: str | None = None
    duplicate_of_source: str | None = None
    similarity: float | None = None


@dataclass
class Gallery:
    cluster: int
    size: int
    members: list[tuple[str, str, bool]] = field(default_factory=list)  # (source, key, kept)


@dataclass
class SelectionFacts:
    location: str
    meta: dict[str, Any]
    rows: int = 0
    by_source: dict[str, dict[str, Any]] = field(default_factory=dict)  # total, kept, dropped{reason: n}
    by_reason: Counter = field(default_factory=Counter)
    examples: dict[tuple[str, str], list[Example]] = field(default_factory=dict)
    levels: list[str] = field(default_factory=list)
    cluster_counts: dict[str, int] = field(default_factory=dict)  # clusters per level (distinct ids)
    galleries: list[Gallery] = field(default_factory=list)
    gallery_level: str | None = None
    notes: list[str] = field(default_factory=list)


def _files(path: Path | str) -> tuple[Path | str, Path | str]:
    p = str(path)
    if p.endswith(PARQUET) or p.endswith(JSON_NAME):
        base = storage.parent(path)
    else:
        base = path
    return storage.join(base, PARQUET), storage.join(base, JSON_NAME)


def _meta(path: Path | str) -> dict[str, Any]:
    if not storage.exists(path):
        raise ReportError(f"{storage.display(str(path))}: missing (a selection is selection.parquet with "
                          "selection.json beside it)")
    return read_json_document(path, "defm-selection", ReportError)


def _check_types(pf: pq.ParquetFile, levels: list[str], where: str) -> None:
    schema = pf.schema_arrow
    want = {"source": pa.types.is_string, "key": pa.types.is_string, "keep": pa.types.is_boolean,
            "reason": pa.types.is_string, "duplicate_of": pa.types.is_string,
            "duplicate_of_source": pa.types.is_string, "similarity": pa.types.is_floating,
            **{lv: pa.types.is_integer for lv in levels}}
    for name, ok in want.items():
        if name in schema.names and not (ok(schema.field(name).type) or pa.types.is_null(schema.field(name).type)):
            raise ReportError(f"{where}: column {name} is {schema.field(name).type}, not what a selection holds")


def read_selection(path: Path | str, sizes: dict[str, int], *, examples: int = 4, gallery_clusters: int = 6,
                   gallery_members: int = 8, seed: int = 0) -> SelectionFacts:
    """The selection at ``path`` (its folder or either file) summarised for the report's sources (their names and
    sample counts: a source whose rows do not number its samples gets a note)."""
    sources = list(sizes)
    parquet, meta_path = _files(path)
    facts = SelectionFacts(storage.display(str(storage.parent(parquet))), _meta(meta_path))
    pf = open_parquet(parquet, "the selection", _REQUIRED)
    where = storage.display(str(parquet))
    names = pf.schema_arrow.names
    facts.levels = sorted((c for c in names if _LEVEL.match(c)), key=lambda c: int(_LEVEL.match(c).group(1)))  # type: ignore[union-attr]
    _check_types(pf, facts.levels, where)
    coarsest = facts.levels[-1] if facts.levels else None
    extra = [c for c in _EXAMPLE_COLUMNS if c in names]
    choices: dict[tuple[str, str], SeededChoice] = {}
    distinct: dict[str, set[int] | None] = {lv: set() for lv in facts.levels}
    cluster_sizes: Counter = Counter()
    unknown: Counter = Counter()
    for batch in batches(pf, list(_REQUIRED) + extra + facts.levels, where):
        facts.rows += batch.num_rows
        groups = pa.table({"s": batch.column("source"), "k": pc.fill_null(batch.column("keep"), False),
                           "r": pc.fill_null(batch.column("reason"), "unknown")})
        for g in groups.group_by(["s", "k", "r"]).aggregate([([], "count_all")]).to_pylist():
            s, n = g["s"], g["count_all"]
            if s not in sources:
                unknown[s] += n
                continue
            slot = facts.by_source.setdefault(s, {"total": 0, "kept": 0, "dropped": Counter()})
            slot["total"] += n
            if g["k"]:
                slot["kept"] += n
            else:
                slot["dropped"][g["r"]] += n
                facts.by_reason[g["r"]] += n
        dropped = pc.invert(pc.fill_null(batch.column("keep"), False))
        _offer_examples(batch.filter(dropped), extra, examples, seed, choices)
        for lv in facts.levels:
            ids = distinct[lv]
            if ids is not None:
                ids.update(v for v in pc.unique(batch.column(lv)).to_pylist() if v is not None)
                if len(ids) > MAX_CLUSTERS:
                    distinct[lv] = None
        if coarsest is not None and distinct[coarsest] is not None:
            for item in pc.value_counts(batch.column(coarsest)).to_pylist() if batch.num_rows else []:
                if item["values"] is not None:
                    cluster_sizes[item["values"]] += item["counts"]
    if unknown:
        shown = ", ".join(f"{s!r} ({n})" for s, n in unknown.most_common(3))
        raise ReportError(f"{where}: rows of sources this report does not show: {shown}; make the report of the "
                          "mixture the selection was made for")
    for name, n in sizes.items():
        got = facts.by_source.get(name, {}).get("total", 0)
        if got != n:
            facts.notes.append(f"source {name}: {got:,} rows in the selection, {n:,} samples in its sets (a "
                               "selection of other sets, or of an older version of them)")
    facts.cluster_counts = {lv: (len(ids) if ids is not None else -1) for lv, ids in distinct.items()}
    facts.examples = {k: c.chosen for k, c in choices.items()}
    declared = (facts.meta.get("counts") or {}).get("by_reason") if isinstance(facts.meta.get("counts"), dict) else None
    if isinstance(declared, dict) and {k: v for k, v in declared.items() if v} != dict(facts.by_reason):
        facts.notes.append(f"{JSON_NAME} counts {dict(sorted(declared.items()))} by reason; the rows say "
                           f"{dict(sorted(facts.by_reason.items()))} (the rows are shown)")
    if coarsest is not None:
        if distinct[coarsest] is None:
            facts.notes.append(f"more than {MAX_CLUSTERS:,} clusters at {coarsest}: no galleries")
        elif cluster_sizes:
            facts.gallery_level = coarsest
            _pick_gallery_members(facts, pf, where, coarsest, cluster_sizes, gallery_clusters, gallery_members, seed)
    return facts


def _offer_examples(batch: pa.RecordBatch, extra: list[str], k: int, seed: int,
                    choices: dict[tuple[str, str], SeededChoice]) -> None:
    """Offer a batch of dropped rows to each (source, reason)'s seeded choice of examples."""
    if not batch.num_rows:
        return
    reasons = pc.fill_null(batch.column("reason"), "unknown")
    pairs = pa.table({"s": batch.column("source"), "r": reasons}).group_by(["s", "r"]).aggregate([])
    for item in pairs.to_pylist():
        s, r = item["s"], item["r"]
        if s is None:
            continue
        part = batch.filter(pc.and_(pc.equal(batch.column("source"), s), pc.equal(reasons, r)))

        def make(idx: np.ndarray, part: pa.RecordBatch = part) -> list[Example]:
            rows = pa.array(idx)
            cols = {c: part.column(c).take(rows).to_pylist() for c in ("key", *extra)}
            sims = cols.get("similarity", [None] * len(idx))
            return [Example(key, (cols.get("duplicate_of") or [None] * len(idx))[j],
                            (cols.get("duplicate_of_source") or [None] * len(idx))[j],
                            float(sims[j]) if isinstance(sims[j], (int, float)) else None)
                    for j, key in enumerate(cols["key"])]

        choices.setdefault((s, r), SeededChoice(k, seed)).offer(part.column("key"), make)


def _pick_gallery_members(facts: SelectionFacts, pf: pq.ParquetFile, where: str, level: str, sizes: Counter,
                          n_clusters: int, n_members: int, seed: int) -> None:
    top = sorted(sizes.items(), key=lambda kv: (-kv[1], kv[0]))[:n_clusters]
    chosen = {c: SeededChoice(n_members, seed) for c, _ in top}
    for batch in batches(pf, ["source", "key", "keep", level], where):
        col = batch.column(level)
        for c, choice in chosen.items():
            part = batch.filter(pc.fill_null(pc.equal(col, c), False))

            def make(idx: np.ndarray, part: pa.RecordBatch = part) -> list[tuple[str, str, bool]]:
                rows = pa.array(idx)
                src, key, keep = (part.column(x).take(rows).to_pylist() for x in ("source", "key", "keep"))
                return [(a, b, c is True) for a, b, c in zip(src, key, keep)]

            choice.offer(part.column("key"), make)
    facts.galleries = [Gallery(int(c), int(n), chosen[c].chosen) for c, n in top]
