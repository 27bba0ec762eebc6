"""A selection (``defm-data curate``'s output): which samples of a mixture to keep, and why the others go.

It is data, like a manifest: the stream, ``shard`` and ``stats`` read it through this module alone (FORMAT.md,
"Selections"). ``SEL/selection.parquet`` has one row per sample of the curated input, source by source, set by
set, each set's rows in its ``index.parquet`` order; ``SEL/selection.json`` names the inputs (every set with the
digest of its shard hashes and its sample count), the embeddings, the configuration and the counts.

What a reader checks before it trusts a row:

* the JSON's format and version, the Parquet's columns and types, and that its row count is the inputs' total
  (from the footer, before any column is read) and its byte size the one the JSON recorded;
* a set is found by the digest of its shards, so a selection made for other inputs (a reconverted set, another
  mixture) is refused instead of masking the wrong samples;
* the set's rows of the selection name its source and, key for key, the keys of its ``index.parquet`` (so no
  duplicate, reordered or missing row passes), and ``keep`` agrees with ``reason``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..errors import DefmError
from .documents import read_json_document

FORMAT_NAME = "defm-selection"
FORMAT_VERSION = 1
PARQUET_NAME = "selection.parquet"
JSON_NAME = "selection.json"
#: the reasons ``curate`` writes; readers accept others (a later tool may add reasons)
REASONS = ("semantic_duplicate", "eval_leak", "balance", "no_embedding", "nonfinite_embedding", "zero_embedding")
STRING_COLUMNS = ("source", "key", "reason", "duplicate_of", "duplicate_of_source")
#: the JSON may not claim more than this many rows (a selection of 4·10⁹ samples is not a real one)
MAX_ROWS = 1 << 32


def cluster_column(level: int) -> str:
    return f"cluster_l{level}"


def schema(levels: int) -> pa.Schema:
    return pa.schema([("source", pa.string()), ("key", pa.string()), ("keep", pa.bool_()),
                      ("reason", pa.string()), ("duplicate_of", pa.string()), ("duplicate_of_source", pa.string()),
                      ("similarity", pa.float32())] + [(cluster_column(i), pa.int32()) for i in range(1, levels + 1)])


class SelectionError(DefmError, ValueError):
    """A selection that cannot be used: malformed, or made for other inputs; the message names the file."""


def set_digest(manifest: Mapping[str, Any]) -> str:
    """The identity of a set's content: a digest of its shards' paths, sha256s and counts, in order."""
    h = hashlib.sha256(b"defm-set-v1|")
    for s in manifest.get("shards", []):
        h.update(f"{s['path']}:{s['sha256']}:{s['num_samples']};".encode())
    return h.hexdigest()[:32]


@dataclass(frozen=True)
class SetRows:
    source: str
    start: int   # first row of the set in selection.parquet
    count: int
    digest: str
    path: str    # where the set was when the selection was made (for messages)


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= MAX_ROWS


class Selection:
    """An opened, checked selection folder (or its ``selection.json``; local or a URL)."""

    def __init__(self, path: str | os.PathLike):
        text = os.fspath(path)
        d = str(storage.parent(text)) if text.rstrip("/").endswith(".json") else text.rstrip("/")
        self.dir = d
        self.json_path = str(storage.join(d, JSON_NAME))
        self.parquet_path = str(storage.join(d, PARQUET_NAME))
        self.where = storage.display(self.json_path)
        self.meta = self._load_json()
        self.levels = int(self.meta["levels"])
        self.sets: list[SetRows] = []
        self.source_rows: dict[str, tuple[int, int]] = {}
        pos = 0
        for src in self.meta["inputs"]:
            start = pos
            for s in src["sets"]:
                self.sets.append(SetRows(src["source"], pos, int(s["num_samples"]), s["digest"], str(s["path"])))
                pos += int(s["num_samples"])
            self.source_rows[src["source"]] = (start, pos)
        self.num_rows = pos
        self._file = self._open_parquet()
        self._by_digest = {s.digest: s for s in self.sets}
        self.digest = hashlib.sha256(json.dumps(self.meta, sort_keys=True).encode()).hexdigest()[:32]

    # ------------------------------------------------------------------------------------------ checks
    def _fail(self, reason: str, where: str | None = None) -> SelectionError:
        return SelectionError(f"{where or self.where}: {reason}")

    def _load_json(self) -> dict[str, Any]:
        try:
            if not storage.exists(self.json_path):
                raise self._fail(f"no {JSON_NAME} (not a selection, or one still being written)",
                                 storage.display(self.dir))
            local = storage.local_copy(self.json_path)
        except (OSError, storage.StorageError) as e:
            raise self._fail(f"unreadable ({e})") from None
        if not local.is_file():
            raise self._fail("not a regular file")
        if local.stat().st_size > 256 << 20:
            raise self._fail(f"{local.stat().st_size} bytes: too large for a selection's JSON")
        meta = read_json_document(self.json_path, FORMAT_NAME, SelectionError)
        v = meta.get("version")
        if not _is_count(v) or v > FORMAT_VERSION:
            raise self._fail(f"version {v!r} is not one this tool reads (up to {FORMAT_VERSION})")
        if not _is_count(meta.get("levels")) or meta["levels"] > 64:
            raise self._fail(f"levels = {meta.get('levels')!r} is not a small count")
        inputs = meta.get("inputs")
        if not isinstance(inputs, list) or not inputs:
            raise self._fail("inputs must be a non-empty list of sources")
        names, digests, total = set(), set(), 0
        for i, src in enumerate(inputs):
            if not isinstance(src, dict) or not isinstance(src.get("source"), str) or not src["source"]:
                raise self._fail(f"inputs[{i}] has no source name")
            if src["source"] in names:
                raise self._fail(f"inputs[{i}]: source {src['source']!r} listed twice")
            names.add(src["source"])
            sets = src.get("sets")
            if not isinstance(sets, list):
                raise self._fail(f"inputs[{i}].sets must be a list")
            for j, s in enumerate(sets):
                ok = isinstance(s, dict) and isinstance(s.get("digest"), str) and _is_count(s.get("num_samples"))
                if not ok:
                    raise self._fail(f"inputs[{i}].sets[{j}] needs a digest and a num_samples count")
                if s["digest"] in digests:
                    raise self._fail(f"inputs[{i}].sets[{j}]: the same set is listed twice")
                digests.add(s["digest"])
                total += s["num_samples"]
        if total > MAX_ROWS:
            raise self._fail(f"the inputs claim {total} samples")
        if not _is_count(meta.get("parquet_bytes")):
            raise self._fail(f"parquet_bytes = {meta.get('parquet_bytes')!r} is not a byte count")
        return meta

    def _open_parquet(self) -> pq.ParquetFile:
        where = storage.display(self.parquet_path)
        try:
            local = storage.local_copy(self.parquet_path)
            if not local.is_file():
                raise self._fail("not a regular file", where)
            size = local.stat().st_size
            if size != self.meta["parquet_bytes"]:
                raise self._fail(f"{size} bytes, but {JSON_NAME} says {self.meta['parquet_bytes']} (truncated, "
                                 "or not the file this selection wrote)", where)
            f = pq.ParquetFile(local)
        except (OSError, storage.StorageError, pa.ArrowException) as e:
            raise self._fail(f"unreadable ({e})", where) from None
        if f.metadata.num_rows != self.num_rows:
            raise self._fail(f"{f.metadata.num_rows} rows, but the inputs of {JSON_NAME} have {self.num_rows} "
                             "samples", where)
        want = schema(self.levels)
        got = f.schema_arrow
        for fld in want:
            if fld.name not in got.names:
                raise self._fail(f"no column {fld.name!r}", where)
            t = got.field(fld.name).type
            ok = t == fld.type or (fld.type == pa.string() and t == pa.large_string())
            if not ok:
                raise self._fail(f"column {fld.name!r} is {t}, expected {fld.type}", where)
        return f

    # ------------------------------------------------------------------------------------------ reading
    def find_set(self, manifest: Mapping[str, Any], where: str) -> SetRows:
        d = set_digest(manifest)
        rows = self._by_digest.get(d)
        if rows is None:
            raise self._fail(f"was made for other inputs: {where} (shard digest {d}) is not among its "
                             f"{len(self.sets)} sets; run `defm-data curate` again for these sets")
        return rows

    def set_batches(self, manifest: Mapping[str, Any], index_keys: Iterable[pa.Array | pa.ChunkedArray],
                    where: str, columns: Sequence[str] = ("keep", "reason")) -> Iterator[pa.Table]:
        """The set's rows (``columns``), one row group of the selection at a time, each checked against the keys of
        the set's ``index.parquet`` (``index_keys``: its key column in file order, in batches of any size): the
        rows name the set's source, their keys are the index's key for key, ``keep`` agrees with ``reason``, and
        the two have the same number of rows. Memory stays at a row group, whatever the set's size."""
        rows = self.find_set(manifest, where)
        cols = list(dict.fromkeys(["source", "key", "keep", "reason", *columns]))
        keys = _KeyStream(iter(index_keys))
        md = self._file.metadata
        pos = 0  # rows of the selection before the current row group
        for g in range(md.num_row_groups):
            n = md.row_group(g).num_rows
            lo, hi = max(pos, rows.start), min(pos + n, rows.start + rows.count)
            pos += n
            if lo >= hi:
                continue
            try:
                t = self._file.read_row_group(g, columns=cols).slice(lo - (pos - n), hi - lo)
            except (OSError, pa.ArrowException) as e:
                raise self._fail(f"unreadable rows ({e})", storage.display(self.parquet_path)) from None
            idx = keys.take(hi - lo)
            if len(idx) != hi - lo:
                raise self._fail(f"{where} has {keys.seen} index rows, the selection {rows.count} for it")
            self._check_rows(rows, t, idx, lo, where)
            yield t.select(list(columns))
        if keys.more():
            raise self._fail(f"{where} has more than the {rows.count} index rows the selection has for it")

    def _check_rows(self, rows: SetRows, t: pa.Table, idx_keys: pa.ChunkedArray, first: int, where: str) -> None:
        tag = f"rows {first}..{first + t.num_rows - 1} ({where})"
        src = t.column("source")
        if src.null_count or not pc.all(pc.equal(src, rows.source)).as_py():
            raise self._fail(f"{tag}: a row names another source than {rows.source!r}")
        sel_keys = t.column("key").cast(pa.string())
        idx_keys = idx_keys.cast(pa.string())
        if sel_keys.null_count or not pc.all(pc.equal(sel_keys, idx_keys)).as_py():
            bad = int(np.argmin(np.asarray(pc.fill_null(pc.equal(sel_keys, idx_keys), False))))
            raise self._fail(f"{tag}: row {first + bad} has key {sel_keys[bad].as_py()!r}, the set's index row "
                             f"{first - rows.start + bad} {idx_keys[bad].as_py()!r} (a selection made for other "
                             "inputs, or edited)")
        keep = t.column("keep")
        if keep.null_count:
            raise self._fail(f"{tag}: a null keep")
        if not pc.all(pc.equal(pc.invert(keep), pc.is_valid(t.column("reason")))).as_py():
            raise self._fail(f"{tag}: a row whose keep and reason disagree (kept with a reason, or dropped "
                             "without one)")

    def set_table(self, manifest: Mapping[str, Any], keys: pa.Array | pa.ChunkedArray, where: str,
                  columns: Sequence[str] = ("keep", "reason")) -> pa.Table:
        """The set's rows (``columns``) as one table, checked as :meth:`set_batches` checks them; ``keys``: the
        keys of its ``index.parquet`` in file order. A key twice is refused too."""
        rows = self.find_set(manifest, where)
        if len(keys) != rows.count:
            raise self._fail(f"{where} has {len(keys)} index rows, the selection {rows.count} for it")
        cols = list(dict.fromkeys(["key", *columns]))
        parts = list(self.set_batches(manifest, [keys], where, cols))
        t = pa.concat_tables(parts) if parts else self._file.schema_arrow.empty_table().select(cols)
        if pc.count_distinct(t.column("key")).as_py() != t.num_rows:
            raise self._fail(f"rows {rows.start}..{rows.start + rows.count - 1} ({where}): duplicate keys")
        return t.select(list(columns))

    def kept_mask(self, manifest: Mapping[str, Any], keys: pa.Array | pa.ChunkedArray, where: str) -> np.ndarray:
        """bool per row of the set's ``index.parquet`` (in file order): True where the selection keeps it."""
        keep = self.set_table(manifest, keys, where, ("keep",)).column("keep")
        return np.asarray(keep.to_numpy(zero_copy_only=False), bool)


class _KeyStream:
    """Keys from batches of any size, taken ``n`` at a time."""

    def __init__(self, batches: Iterator[pa.Array | pa.ChunkedArray]):
        self._batches = batches
        self._buf: list[pa.Array] = []
        self._held = 0
        self.seen = 0

    def _fill(self, n: int) -> None:
        while self._held < n:
            nxt = next(self._batches, None)
            if nxt is None:
                return
            chunks = nxt.chunks if isinstance(nxt, pa.ChunkedArray) else [nxt]
            self._buf += [c for c in chunks if len(c)]
            self._held += len(nxt)
            self.seen += len(nxt)

    def take(self, n: int) -> pa.ChunkedArray:
        self._fill(n)
        out, need = [], min(n, self._held)
        while need:
            c = self._buf[0]
            if len(c) <= need:
                out.append(self._buf.pop(0))
                need -= len(c)
            else:
                out.append(c.slice(0, need))
                self._buf[0] = c.slice(need)
                need = 0
        got = sum(len(c) for c in out)
        self._held -= got
        return pa.chunked_array(out, type=out[0].type if out else pa.string())

    def more(self) -> bool:
        self._fill(1)
        return self._held > 0


def open_selection(path: str | os.PathLike | Selection) -> Selection:
    return path if isinstance(path, Selection) else Selection(path)


def resolve_path(raw: str, base: Path | str) -> str:
    """A ``selection:`` entry of a mixture: a URL, or a path relative to ``base``."""
    text = os.path.expandvars(os.path.expanduser(raw))
    if storage.is_remote(text):
        return text
    if storage.is_remote(base):
        return str(storage.join(base, text))
    p = Path(text)
    return str(p if p.is_absolute() else Path(base) / p)
