"""What a curation selection decided about the report's sets (``SEL/selection.parquet`` + ``selection.json``,
written by ``defm-data curate``): counts by reason per source, the removed duplicates beside the sample each
duplicates, examples of the other reasons, and galleries of the largest clusters.

The selection is read through :mod:`defm_data.format.selection`, the reader the stream, ``shard`` and ``stats``
use: the file is validated there (format, columns, row count, byte size), each of the report's sets is found in it
by the digest of its shards, and its rows are checked key for key against the set's index. A set the selection was
not made for is a note, not an error (the report still shows the others); a selection that fails a check is an
error. Rows are read one row group at a time, with the index's keys in batches, so memory does not grow with the
selection. Which duplicates and which cluster members are shown is :mod:`defm_data.curate.picks`, the choice of
``curate``'s own pictures, so the report shows the samples ``duplicates.png`` and ``clusters.png`` show.
Unknown reasons are shown like known ones.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .. import storage
from ..curate.picks import MAX_CLUSTERS, DuplicatePairs, LargestClusters
from ..format.selection import Selection, SelectionError, cluster_column, open_selection
from .gather import ReportError, SeededChoice, SetInfo, SourceFacts, index_keys

_PAIR_COLUMNS = ("duplicate_of", "duplicate_of_source", "similarity")
#: the reason whose rows are shown as pairs (removed duplicate, kept twin)
SEMANTIC_DUPLICATE = "semantic_duplicate"


@dataclass
class Example:
    source: str
    key: str
    duplicate_of: str | None = None
    duplicate_of_source: str | None = None
    similarity: float | None = None


@dataclass
class Gallery:
    cluster: int
    size: int
    kept: int
    members: list[tuple[str, str, bool]] = field(default_factory=list)  # (source, key, kept)


@dataclass
class SelectionFacts:
    location: str
    meta: dict[str, Any]
    rows: int = 0  # rows of the report's sets
    by_source: dict[str, dict[str, Any]] = field(default_factory=dict)  # total, kept, dropped{reason: n}
    by_reason: Counter = field(default_factory=Counter)
    pairs: list[Example] = field(default_factory=list)  # removed duplicates to show (curate.picks)
    examples: dict[tuple[str, str], list[Example]] = field(default_factory=dict)  # the other reasons
    levels: list[str] = field(default_factory=list)
    cluster_counts: dict[str, int] = field(default_factory=dict)  # distinct clusters per level (-1: too many)
    galleries: list[Gallery] = field(default_factory=list)
    gallery_level: str | None = None
    notes: list[str] = field(default_factory=list)


def _float_or_none(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and np.isfinite(v) else None


class _Reader:
    """The report's sets in the selection, read set by set (see the module docstring)."""

    def __init__(self, sel: Selection, sources: Sequence[SourceFacts]):
        self.sel = sel
        self.found: list[tuple[str, SetInfo]] = []
        self.missing: list[str] = []
        self.unshown = {r.digest: r for r in sel.sets}  # the selection's sets this report does not show
        for f in sources:
            for s in f.sets:
                try:
                    self.unshown.pop(sel.find_set(s.manifest, s.location).digest, None)
                    self.found.append((f.name, s))
                except SelectionError:
                    self.missing.append(s.location)

    def batches(self, columns: Sequence[str]) -> Iterator[tuple[str, pa.Table]]:
        for source, s in self.found:
            for t in self.sel.set_batches(s.manifest, index_keys(s), s.location, columns):
                yield source, t


def read_selection(path: Any, sources: Sequence[SourceFacts], *, examples: int = 4, seed: int = 0) -> SelectionFacts:
    """The selection at ``path`` (its folder or either file, local or a URL) summarised for ``sources``."""
    sel = open_selection(path)
    facts = SelectionFacts(storage.display(sel.dir), sel.meta)
    reader = _Reader(sel, sources)
    if not reader.found:
        raise ReportError(f"{sel.where}: was made for other inputs: none of this report's sets is among its "
                          f"{len(sel.sets)} sets")
    facts.levels = [cluster_column(i) for i in range(1, sel.levels + 1)]
    extra = list(_PAIR_COLUMNS) + facts.levels
    choices: dict[tuple[str, str], SeededChoice] = {}
    pairs = DuplicatePairs(seed=seed)
    clusters = LargestClusters()
    distinct: dict[str, set[int] | None] = {lv: set() for lv in facts.levels}
    for source, t in reader.batches(["key", "keep", "reason", *extra]):
        facts.rows += t.num_rows
        keep = np.asarray(t.column("keep").to_numpy(zero_copy_only=False), bool)
        reasons = t.column("reason")
        slot = facts.by_source.setdefault(source, {"total": 0, "kept": 0, "dropped": Counter()})
        slot["total"] += t.num_rows
        slot["kept"] += int(keep.sum())
        for item in pc.value_counts(reasons.drop_null()).to_pylist() if t.num_rows > keep.sum() else []:
            slot["dropped"][item["values"]] += item["counts"]
            facts.by_reason[item["values"]] += item["counts"]
        dup = np.asarray(pc.fill_null(pc.equal(reasons, SEMANTIC_DUPLICATE), False).to_numpy(zero_copy_only=False))
        if dup.any():
            d = t.filter(pa.array(dup))
            sim = np.asarray(pc.fill_null(d.column("similarity"), float("nan")).to_numpy(zero_copy_only=False))
            pairs.offer(d.column("key"), sim, _examples(d, source))
        others = t.filter(pa.array(~keep & ~dup))
        _offer_examples(others, source, examples, seed, choices)
        for lv in facts.levels:
            ids = distinct[lv]
            if ids is not None:
                ids.update(v for v in pc.unique(t.column(lv)).to_pylist() if v is not None)
                if len(ids) > MAX_CLUSTERS:
                    distinct[lv] = None
        if facts.levels:
            clusters.count(_labels(t, facts.levels[0]), keep)
    facts.cluster_counts = {lv: (len(ids) if ids is not None else -1) for lv, ids in distinct.items()}
    facts.pairs = pairs.chosen
    facts.examples = {k: c.chosen for k, c in sorted(choices.items())}
    if facts.levels and not clusters.too_many and clusters.num_clusters:
        facts.gallery_level = facts.levels[0]
        for source, t in reader.batches(["key", "keep", facts.gallery_level]):
            keep = np.asarray(t.column("keep").to_numpy(zero_copy_only=False), bool)
            clusters.offer(_labels(t, facts.gallery_level), keep, _members(t, source, keep))
        members = clusters.members
        facts.galleries = [Gallery(c, size, kept, members.get(c, [])) for c, size, kept in clusters.largest()]
    elif clusters.too_many:
        facts.notes.append(f"more than {MAX_CLUSTERS:,} clusters at {facts.levels[0]}: no galleries")
    _notes(facts, sel, reader)
    return facts


def _notes(facts: SelectionFacts, sel: Selection, reader: _Reader) -> None:
    for where in reader.missing:
        facts.notes.append(f"{where}: not in this selection (it was made for other sets, or an older version of "
                           "this one): its samples are not counted here")
    others = sum(r.count for r in reader.unshown.values())
    if reader.unshown:
        names = sorted({r.source for r in reader.unshown.values()})
        facts.notes.append(f"the selection holds {others:,} more rows, of sets this report does not show (of "
                           f"source{'s' if len(names) > 1 else ''} {', '.join(names)})")
    declared = (facts.meta.get("counts") or {}).get("by_reason") if isinstance(facts.meta.get("counts"), dict) else None
    if not others and not reader.missing and isinstance(declared, dict) and \
            {k: v for k, v in declared.items() if v} != dict(facts.by_reason):
        facts.notes.append(f"selection.json counts {dict(sorted(declared.items()))} by reason; the rows say "
                           f"{dict(sorted(facts.by_reason.items()))} (the rows are shown)")


def _labels(t: pa.Table, level: str) -> np.ndarray:
    return np.asarray(pc.fill_null(t.column(level), -1).to_numpy(zero_copy_only=False), np.int64)


def _examples(t: pa.Table, source: str):
    def make(idx: np.ndarray) -> list[Example]:
        rows = pa.array(idx)
        cols = {c: t.column(c).take(rows).to_pylist() for c in ("key", *_PAIR_COLUMNS)}
        return [Example(source, k, d, ds, _float_or_none(s)) for k, d, ds, s in
                zip(cols["key"], cols["duplicate_of"], cols["duplicate_of_source"], cols["similarity"])]
    return make


def _members(t: pa.Table, source: str, keep: np.ndarray):
    def make(idx: np.ndarray) -> list[tuple[str, str, bool]]:
        return [(source, k, bool(keep[i])) for i, k in zip(idx.tolist(), t.column("key").take(pa.array(idx)).to_pylist())]
    return make


def _offer_examples(t: pa.Table, source: str, k: int, seed: int,
                    choices: dict[tuple[str, str], SeededChoice]) -> None:
    """Offer dropped rows (not duplicates) to each (source, reason)'s seeded choice of examples."""
    if not t.num_rows:
        return
    for reason in pc.unique(t.column("reason")).to_pylist():
        part = t.filter(pc.equal(t.column("reason"), reason))
        choices.setdefault((source, reason), SeededChoice(k, seed)).offer(
            part.column("key").combine_chunks(), _examples(part, source))
