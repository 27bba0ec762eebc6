"""``verify``'s whole-index checks, in bounded memory, and each shard's rows handed to its task.

The index is read in batches of :data:`BATCH_ROWS` rows, never as a whole list of rows:

* its row count (from the Parquet footer, before any column is read) against the manifest, its columns and
  their types, its sha256 against the manifest's ``index_sha256`` where the manifest records one;
* rows naming shards the manifest does not list;
* keys in more than one row: every key's 64-bit digest (:func:`defm_data.stream.index.key_digests`, 8 bytes a
  row) is sorted, and only the keys of repeated digests are read again and compared as strings.

Then each shard's rows go to ``<rows>/<position>.arrow`` (Arrow IPC), which that shard's task reads and compares
with the tar. Sets written by this tool list their rows shard by shard, so the rows are written as they stream
by; an index in another order is grouped in memory first (its own columns, once).
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..format.manifest import INDEX_SCHEMA, atomic_write_json, open_index
from ..format.shards import sha256_file
from ..stream.index import key_digests

ROWS_DIR = "rows"
CHECKED = "index.json"
BATCH_ROWS = 1 << 16
#: distinct unknown shard names remembered for the message
_UNKNOWN_KEPT = 64
_NULL_KEY = np.uint64(0x9E3779B97F4A7C15)  # the digest a null key counts as (nulls repeat like a key)


@dataclass
class IndexCheck:
    problems: list[str] = field(default_factory=list)
    usable: bool = False  # rows could be read and typed: each shard's rows are in the rows folder


class _Unusable(Exception):
    pass


def check_index(idx_path: str | Path, m: dict[str, Any], rows_dir: Path, *, rows: bool) -> IndexCheck:
    """The index's problems, and with ``rows`` each shard's rows written under ``rows_dir``; done once per pass
    (the result is kept in ``rows_dir``, so ``--part`` runs and a resumed run reuse it)."""
    done = rows_dir / CHECKED
    try:
        rec = json.loads(done.read_text())
        if rec["rows"] or not rows:
            return IndexCheck(list(rec["problems"]), bool(rec["usable"]))
    except (OSError, ValueError, KeyError, TypeError):
        pass
    rows_dir.mkdir(parents=True, exist_ok=True)
    for p in rows_dir.glob("*.arrow"):
        p.unlink()
    check = IndexCheck()
    try:
        _check(idx_path, m, rows_dir if rows else None, check)
        check.usable = True
    except _Unusable:
        for p in rows_dir.glob("*.arrow"):
            p.unlink()
    atomic_write_json(done, {"problems": check.problems, "usable": check.usable, "rows": rows})
    return check


def _check(idx_path: str | Path, m: dict[str, Any], rows_dir: Path | None, check: IndexCheck) -> None:
    problems = check.problems
    if not storage.exists(idx_path):
        problems.append(f"{idx_path}: missing")
        raise _Unusable
    try:
        pf = open_index(idx_path, max_rows=m["num_samples"])
    except (OSError, ValueError, pa.ArrowException, storage.StorageError) as e:
        problems.append(f"{idx_path}: unreadable ({e})")
        raise _Unusable from None
    recorded = m.get("index_sha256")
    if recorded is not None:
        digest = sha256_file(storage.local_copy(idx_path))
        if digest != recorded:
            problems.append(f"{idx_path}: sha256 {digest[:12]}…, manifest says {recorded[:12]}…")
    missing = [n for n in INDEX_SCHEMA.names if n not in pf.schema_arrow.names]
    if missing:
        problems.append(f"{idx_path}: missing columns {missing}")
        raise _Unusable
    names = [s["path"] for s in m["shards"]]
    try:
        sid, digests = _shard_ids_and_digests(pf, names, problems, idx_path)
        if len(sid) != m["num_samples"]:
            problems.append(f"{idx_path}: {len(sid)} rows, manifest says {m['num_samples']} samples")
        _repeated_keys(pf, digests, problems, idx_path)
        if rows_dir is not None:
            _write_rows(pf, sid, rows_dir)
    except (OSError, pa.ArrowException) as e:
        problems.append(f"{idx_path}: unreadable ({e})")
        raise _Unusable from None
    except _WrongType as e:
        problems.append(f"{idx_path}: columns of the wrong type ({e})")
        raise _Unusable from None


class _WrongType(Exception):
    pass


def _batches(pf: pq.ParquetFile, columns: list[str]) -> Iterator[pa.Table]:
    schema = pa.schema([INDEX_SCHEMA.field(c) for c in columns])
    for b in pf.iter_batches(batch_size=BATCH_ROWS, columns=columns):
        try:
            yield pa.Table.from_batches([b]).select(columns).cast(schema)
        except (ValueError, pa.ArrowException) as e:
            raise _WrongType(str(e)) from None


def _shard_ids_and_digests(pf: pq.ParquetFile, names: list[str], problems: list[str],
                           idx_path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Every row's shard position in the manifest (-1: a shard it does not list) and key digest."""
    value_set = pa.array(names, pa.string())
    sids, digests = [], []
    unknown: set[Any] = set()
    for t in _batches(pf, ["shard", "key"]):
        sid = np.asarray(pc.fill_null(pc.index_in(t.column("shard"), value_set=value_set), -1)
                         .to_numpy(zero_copy_only=False), np.int32)
        if (sid < 0).any() and len(unknown) < _UNKNOWN_KEPT:
            unknown.update(t.column("shard").filter(pa.array(sid < 0)).unique().to_pylist()[:_UNKNOWN_KEPT])
        sids.append(sid)
        digests.append(_digests(t.column("key")))
    if unknown:
        problems.append(f"{idx_path}: rows name shards the manifest does not list: {sorted(unknown, key=str)[:3]}")
    return (np.concatenate(sids) if sids else np.zeros(0, np.int32),
            np.concatenate(digests) if digests else np.zeros(0, np.uint64))


def _digests(keys: pa.ChunkedArray) -> np.ndarray:
    """64-bit digests of keys; a null key gets one fixed digest and a key too long for the vectorised digest its
    own digest computed one by one."""
    from ..stream.index import key_digest

    out, usable = key_digests(keys)
    for i in np.flatnonzero(~usable):
        k = keys[int(i)].as_py()
        out[i] = _NULL_KEY if k is None else np.uint64(key_digest(k))
    return out


def _repeated_keys(pf: pq.ParquetFile, digests: np.ndarray, problems: list[str], idx_path: str | Path) -> None:
    """Keys in more than one row. Only keys whose digest repeats are read as strings and counted."""
    s = np.sort(digests)
    candidates = np.unique(s[1:][s[1:] == s[:-1]])
    if not len(candidates):
        return
    counts: Counter = Counter()
    pos = 0
    for t in _batches(pf, ["key"]):
        n = t.num_rows
        hit = np.flatnonzero(np.isin(digests[pos:pos + n], candidates))
        if len(hit):
            counts.update(t.column("key").take(pa.array(hit)).to_pylist())
        pos += n
    dup = [k for k, c in counts.items() if c > 1]
    if dup:
        problems.append(f"{idx_path}: {len(dup)} keys appear in more than one row (e.g. {dup[0]!r})")


def _write_rows(pf: pq.ParquetFile, sid: np.ndarray, rows_dir: Path) -> None:
    """Each shard's rows (all columns, in index order) to ``<rows_dir>/<position>.arrow``."""
    known = sid[sid >= 0]
    if len(known) < 2 or bool(np.all(known[1:] >= known[:-1])):  # shard by shard, as this tool writes them
        tables = _batches(pf, INDEX_SCHEMA.names)
        order = None
    else:  # grouped in memory: the index's own columns, once
        whole = pa.concat_tables(list(_batches(pf, INDEX_SCHEMA.names)))
        keep = np.flatnonzero(sid >= 0)
        order = keep[np.argsort(sid[keep], kind="stable")]
        tables = iter([whole.take(pa.array(order))])
        sid = sid[order]
    pending: list[pa.Table] = []
    current = -1
    pos = 0
    for t in tables:
        s = sid[pos:pos + t.num_rows] if order is None else sid
        pos += t.num_rows
        cuts = np.flatnonzero(np.diff(s)) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(s)]):
            if a == b:
                continue
            k = int(s[a])
            if k < 0:  # a row of a shard the manifest does not list: no shard's task sees it
                continue
            if k != current:
                _flush(rows_dir, current, pending)
                current = k
            pending.append(t.slice(int(a), int(b - a)))
    _flush(rows_dir, current, pending)


def _flush(rows_dir: Path, position: int, pending: list[pa.Table]) -> None:
    if position >= 0 and pending:
        table = pa.concat_tables(pending)
        tmp = rows_dir / f".{position:06d}.arrow.tmp"
        with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, table.schema) as w:
            w.write_table(table)
        tmp.replace(rows_dir / f"{position:06d}.arrow")
    pending.clear()
