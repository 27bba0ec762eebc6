"""The report's numbers, from each set's manifest and Parquet index alone (no shard is read here).

A source's index is read in batches of only the columns needed, twice: the first pass counts resolutions,
splits and labels, fills the histograms, keeps the rows the seeded hash chooses for the grid, and feeds the exact
quantiles their first pass (:mod:`.quantiles`); the second pass reads the four summary columns again to pin the
quantiles. Memory stays flat in the number of samples. A mixture's per-epoch quotas are the stream's own
(:func:`defm_data.stream.mixture.compute_quotas`).
"""
from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..errors import DefmError
from ..format.manifest import INDEX_NAME, MANIFEST_NAME, load_manifest, merge_curation, merge_skips, open_index
from ..sets.stats import HIST_RANGE, VF_BINS, hist_edges
from ..stream.index import key_digests
from ..stream.mixture import MixtureConfig, MixtureError, compute_quotas, load_mixture
from ..stream.plan import derive, mix64
from .quantiles import ExactQuantiles

#: the per-sample summary columns whose distributions the report shows
SUMMARY_COLUMNS = ("valid_fraction", "depth_min", "depth_median", "depth_max")
QUANTILES = (0.0, 0.01, 0.05, 0.5, 0.95, 0.99, 1.0)
_REQUIRED = ("key", "shard", "offset", "size", "width", "height", *SUMMARY_COLUMNS)
_OPTIONAL = ("split", "label")
_BATCH_ROWS = 1 << 16
#: distinct resolutions kept per source; beyond this the rest are counted together (a hostile index stays small)
_MAX_RESOLUTIONS = 4096


class ReportError(DefmError):
    """A report that cannot be made from its inputs; the message names the file and the reason."""


@dataclass
class ChosenRow:
    """One index row the seeded hash picked, with where its bytes are."""

    key: str
    set_index: int
    shard: str | None  # the shard's location, None when the row names no shard of its manifest
    offset: int
    size: int


class SeededChoice:
    """The ``k`` items with the smallest seeded hash of their key, kept while batches stream past.

    The score is splitmix64 of the key's digest (:func:`defm_data.stream.index.key_digests`) mixed with a seed
    derived from ``seed``: the same keys and seed choose the same items, whatever the order or batching."""

    def __init__(self, k: int, seed: int):
        self.k = int(k)
        self._salt = np.uint64(derive(seed, "report-sample"))
        self._items: list[tuple[int, Any]] = []

    def offer(self, keys: pa.Array, payload: Callable[[np.ndarray], list[Any]]) -> None:
        """Offer the rows of ``keys``; ``payload(rows)`` makes the items of the rows that may be kept."""
        if self.k <= 0 or not len(keys):
            return
        digest, usable = key_digests(pa.chunked_array([keys]))
        with np.errstate(over="ignore"):
            score = mix64(digest ^ self._salt)
        idx = np.flatnonzero(usable)
        if len(idx) > self.k:
            idx = idx[np.argpartition(score[idx], self.k - 1)[:self.k]]
        if len(self._items) >= self.k:
            idx = idx[score[idx] < self._items[-1][0]]
        if not len(idx):
            return
        self._items.extend(zip(score[idx].tolist(), payload(idx)))
        self._items.sort(key=lambda item: item[0])
        del self._items[self.k:]

    @property
    def chosen(self) -> list[Any]:
        """The kept items, smallest score first."""
        return [item for _, item in self._items]


def _chosen_rows(batch: pa.RecordBatch, set_index: int, shard_paths: Mapping[str, str]) -> Callable:
    def make(idx: np.ndarray) -> list[ChosenRow]:
        rows = pa.array(idx)
        keys = batch.column("key").take(rows).to_pylist()
        shards = batch.column("shard").take(rows).to_pylist()
        offsets = _int_values(batch.column("offset").take(rows))
        sizes = _int_values(batch.column("size").take(rows))
        return [ChosenRow(k, set_index, shard_paths.get(sh) if isinstance(sh, str) else None, o, z)
                for k, sh, o, z in zip(keys, shards, offsets, sizes)]
    return make


def _int_values(col: pa.Array) -> list[int]:
    try:
        return [v if isinstance(v, int) else -1 for v in col.cast(pa.int64()).to_pylist()]
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return [-1] * len(col)


@dataclass
class SetInfo:
    """One converted set of a source: where it is and its manifest."""

    location: str  # as printed (credentials stripped)
    path: Path | str
    manifest: dict[str, Any]


@dataclass
class SourceFacts:
    """Everything the report says about one source that the manifests and indexes tell."""

    name: str
    sets: list[SetInfo]
    weight: float | None = None
    repeat: float | None = None
    cap: int | None = None
    num_samples: int = 0  # Σ the manifests' shard counts (what the stream plans with)
    num_shards: int = 0
    total_bytes: int = 0
    index_rows: int = 0
    resolutions: Counter = field(default_factory=Counter)
    other_resolutions: int = 0
    splits: Counter = field(default_factory=Counter)
    labels: Counter = field(default_factory=Counter)
    quantiles: dict[str, list[float]] = field(default_factory=dict)
    missing: dict[str, int] = field(default_factory=dict)  # null or NaN entries per summary column
    depth_hist: dict[str, np.ndarray] = field(default_factory=dict)  # per depth column, over hist_edges()
    depth_out_of_range: dict[str, tuple[int, int, int]] = field(default_factory=dict)  # (zero, below, above)
    vf_hist: np.ndarray = field(default_factory=lambda: np.zeros(VF_BINS, np.int64))
    skipped: dict[str, Any] = field(default_factory=dict)
    ignored: dict[str, Any] = field(default_factory=dict)
    curation: dict[str, Any] = field(default_factory=dict)
    chosen: list[ChosenRow] = field(default_factory=list)
    quota: int | None = None


@dataclass
class ReportInputs:
    """The mixture (or one set, as a one-source mixture) and its sources' facts."""

    target: str
    is_mixture: bool
    mixture: MixtureConfig
    sources: list[SourceFacts]
    epoch_samples: int | None
    plan_problem: str | None  # why the stream would refuse this mixture's quotas, if it would


def is_mixture_file(target: Any) -> bool:
    """Whether ``target`` names a mixture (a file, a dict, a config) rather than one set (its folder or manifest)."""
    if isinstance(target, (Mapping, MixtureConfig)):
        return True
    text = str(target)
    if storage.is_remote(text):
        return text.rstrip("/").endswith((".yaml", ".yml"))
    p = Path(text)
    return not (p.is_dir() or p.name == MANIFEST_NAME)


def gather(target: Any, *, choose: int, seed: int = 0, progress: bool = False) -> ReportInputs:
    """Read every source's manifests and index; ``choose`` rows per source are picked for sampling."""
    try:
        mixture = load_mixture(target)
    except (OSError, storage.StorageError) as e:
        raise ReportError(f"{storage.display(str(target))}: {e}") from e
    sources = []
    for src in mixture.sources:
        facts = SourceFacts(src.name, [], src.weight, src.repeat, src.cap)
        for p in src.paths:
            m = load_manifest(p)
            facts.sets.append(SetInfo(storage.display(str(p)), p, m))
        sources.append(facts)
    from tqdm import tqdm

    total_rows = sum(int(s.manifest["num_samples"]) for f in sources for s in f.sets)
    with tqdm(total=2 * total_rows, unit="row", desc="report: index", disable=not progress) as bar:
        for facts in sources:
            _gather_source(facts, choose, seed, bar)
    sizes = [f.num_samples for f in sources]
    plan_problem = None
    epoch = None
    try:
        quotas = compute_quotas(mixture, sizes)
        for f, q in zip(sources, quotas):
            f.quota = q
        epoch = sum(quotas)
    except MixtureError as e:
        plan_problem = str(e)
    return ReportInputs(storage.display(str(target)) if not isinstance(target, (Mapping, MixtureConfig))
                        else mixture.origin, is_mixture_file(target), mixture, sources, epoch, plan_problem)


def _index_location(s: SetInfo) -> Path | str:
    return storage.join(s.path, s.manifest.get("index", INDEX_NAME))


def batches(pf: pq.ParquetFile, columns: list[str], where: str) -> Iterator[pa.RecordBatch]:
    """The file's ``columns`` in batches of ``_BATCH_ROWS`` rows; a read failure names ``where``."""
    try:
        yield from pf.iter_batches(batch_size=_BATCH_ROWS, columns=columns)
    except (OSError, pa.ArrowException) as e:
        raise ReportError(f"{where}: cannot read ({e})") from e


def _open_index(s: SetInfo) -> pq.ParquetFile:
    """A source set's index, opened by the format's reader (its row and byte bounds), with the columns read here."""
    location = _index_location(s)
    where = storage.display(str(location))
    try:
        pf = open_index(location, max_rows=int(s.manifest["num_samples"]))
    except (OSError, storage.StorageError, pa.ArrowException) as e:  # ArrowInvalid first: also a ValueError
        raise ReportError(f"{where}: cannot read the per-sample index ({e})") from e
    except ValueError as e:  # open_index's bounds (its message names the file)
        raise ReportError(str(e)) from None
    missing = [c for c in _REQUIRED if c not in pf.schema_arrow.names]
    if missing:
        raise ReportError(f"{where}: the per-sample index lacks the column(s) {', '.join(missing)}")
    return pf


def index_keys(s: SetInfo) -> Iterator[pa.Array]:
    """The key column of a set's index in file order, batch by batch."""
    where = storage.display(str(_index_location(s)))
    for batch in batches(_open_index(s), ["key"], where):
        yield batch.column("key")


def _floats(col: pa.Array) -> np.ndarray:
    """A column as float32 with nulls as NaN (a column of another type counts as all missing)."""
    try:
        col = col.cast(pa.float32())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return np.full(len(col), np.nan, np.float32)
    return np.asarray(pc.fill_null(col, float("nan")).to_numpy(zero_copy_only=False), np.float32)


def _gather_source(facts: SourceFacts, choose: int, seed: int, bar: Any) -> None:
    quant = {c: ExactQuantiles(QUANTILES) for c in SUMMARY_COLUMNS}
    missing = Counter({c: 0 for c in SUMMARY_COLUMNS})
    edges = hist_edges()
    depth_hist = {c: np.zeros(len(edges) - 1, np.int64) for c in SUMMARY_COLUMNS[1:]}
    out_of_range = {c: [0, 0, 0] for c in SUMMARY_COLUMNS[1:]}
    choice = SeededChoice(choose, seed)
    opened = []
    for si, s in enumerate(facts.sets):
        m = s.manifest
        facts.num_samples += sum(int(sh["num_samples"]) for sh in m["shards"])
        facts.num_shards += len(m["shards"])
        facts.total_bytes += sum(int(sh["bytes"]) for sh in m["shards"])
        merge_skips(facts.skipped, _reasons(m.get("skipped")))
        merge_skips(facts.ignored, _reasons(m.get("ignored")))
        cur = m.get("curation") if isinstance(m.get("curation"), dict) else {}
        merge_curation(facts.curation, {"kept": cur.get("kept", 0) if isinstance(cur.get("kept"), int) else 0,
                                        "dropped": {k: v for k, v in (cur.get("dropped") or {}).items()
                                                    if isinstance(v, int)} if isinstance(cur.get("dropped"), dict)
                                        else {}})
        pf = _open_index(s)
        opened.append(pf)
        where = storage.display(str(_index_location(s)))
        shard_paths = {sh["path"]: str(storage.join(s.path, sh["path"])) for sh in m["shards"]}
        cols = list(_REQUIRED) + [c for c in _OPTIONAL if c in pf.schema_arrow.names]
        for batch in batches(pf, cols, where):
            facts.index_rows += batch.num_rows
            _count_resolutions(facts, batch)
            for c in _OPTIONAL:
                if c in batch.schema.names:
                    counter = facts.splits if c == "split" else facts.labels
                    for item in pc.value_counts(batch.column(c)).to_pylist() if batch.num_rows else []:
                        if item["values"] is not None:
                            counter[item["values"]] += item["counts"]
            vals = {c: _floats(batch.column(c)) for c in SUMMARY_COLUMNS}
            for c, v in vals.items():
                quant[c].add(v)
                missing[c] += int(np.isnan(v).sum())
            vf = vals["valid_fraction"]
            vf = vf[(vf >= 0) & (vf <= 1)]
            facts.vf_hist += np.histogram(vf, bins=VF_BINS, range=(0.0, 1.0))[0]
            for c in SUMMARY_COLUMNS[1:]:
                d = vals[c][~np.isnan(vals[c])]
                pos = d[d > 0]
                depth_hist[c] += np.histogram(pos, bins=edges)[0]
                zero_below_above = out_of_range[c]
                zero_below_above[0] += int((d <= 0).sum())
                zero_below_above[1] += int((pos < HIST_RANGE[0]).sum())
                zero_below_above[2] += int((pos > HIST_RANGE[1]).sum())
            choice.offer(batch.column("key"), _chosen_rows(batch, si, shard_paths))
            bar.update(batch.num_rows)
    for q in quant.values():
        q.start_second_pass()
    for s, pf in zip(facts.sets, opened):
        where = storage.display(str(_index_location(s)))
        for batch in batches(pf, list(SUMMARY_COLUMNS), where):
            for c in SUMMARY_COLUMNS:
                quant[c].add_second(_floats(batch.column(c)))
            bar.update(batch.num_rows)
    facts.quantiles = {c: q.result() for c, q in quant.items()}
    facts.missing = dict(missing)
    facts.depth_hist = depth_hist
    facts.depth_out_of_range = {c: tuple(v) for c, v in out_of_range.items()}  # type: ignore[misc]
    facts.chosen = choice.chosen


def _count_resolutions(facts: SourceFacts, batch: pa.RecordBatch) -> None:
    if not batch.num_rows:
        return
    sizes = pa.table({"w": batch.column("width"), "h": batch.column("height")})
    for item in sizes.group_by(["w", "h"]).aggregate([([], "count_all")]).to_pylist():
        wh = (item["w"], item["h"])
        if wh in facts.resolutions or len(facts.resolutions) < _MAX_RESOLUTIONS:
            facts.resolutions[wh] += item["count_all"]
        else:
            facts.other_resolutions += item["count_all"]


def _reasons(raw: Any) -> dict[str, Any]:
    """A manifest's ``skipped`` / ``ignored`` map with only well-formed entries (counts, string examples)."""
    out: dict[str, Any] = {}
    if not isinstance(raw, dict):
        return out
    for reason, v in raw.items():
        if isinstance(reason, str) and isinstance(v, dict) and isinstance(v.get("count"), int):
            ex = v.get("examples") if isinstance(v.get("examples"), list) else []
            out[reason] = {"count": v["count"], "examples": [e for e in ex if isinstance(e, str)]}
    return out


def input_root(s: SetInfo) -> Path | None:
    """The local input folder a converted set records (``input``), when it still exists here."""
    raw = s.manifest.get("input")
    if not isinstance(raw, (str, os.PathLike)) or not str(raw) or storage.is_remote(str(raw)):
        return None
    p = Path(raw)
    return p if p.is_dir() else None



def find_rows(facts: SourceFacts, keys: set[str]) -> dict[str, ChosenRow]:
    """The index rows of ``keys`` in a source's sets (one pass over the key and location columns)."""
    found: dict[str, ChosenRow] = {}
    if not keys:
        return found
    wanted = pa.array(sorted(keys), pa.string())
    for si, s in enumerate(facts.sets):
        pf = _open_index(s)
        shard_paths = {sh["path"]: str(storage.join(s.path, sh["path"])) for sh in s.manifest["shards"]}
        for batch in batches(pf, ["key", "shard", "offset", "size"], storage.display(str(_index_location(s)))):
            hit = batch.filter(pc.fill_null(pc.is_in(batch.column("key"), value_set=wanted), False))
            if hit.num_rows:
                for row in _chosen_rows(hit, si, shard_paths)(np.arange(hit.num_rows)):
                    found.setdefault(row.key, row)
    return found
