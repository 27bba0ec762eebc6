"""A converted set: its ``manifest.json`` and Parquet per-sample index.

manifest.json::

    {"format": "defm-depth-shards", "format_version": 1, "tool_version": "...", "source": "redwood",
     "options": {...}, "curation_options": {...}, "created": "2026-...Z", "num_samples": N,
     "shards": [{"path", "num_samples", "bytes", "sha256", "first_key", "last_key"}, ...],
     "skipped": {"reason": {"count": n, "examples": ["file: why", ...]}},
     "curation": {"kept": n, "dropped": {"reason": n}},
     "index": "index.parquet", "index_sha256": "...", "record_version": 1}
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import re
from pathlib import Path
from typing import Any, Iterable, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from .bounded import short_repr
from .documents import read_json_document
from .record import RECORD_VERSION
from ..errors import DefmError
from .. import storage
from ..util import atomic_write_bytes as _atomic_write_bytes

FORMAT_NAME = "defm-depth-shards"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
INDEX_NAME = "index.parquet"
MAX_EXAMPLES = 5
#: uncompressed bytes an index row may take on average (keys and origins are short; a footer claiming more is
#: refused before any column is read)
MAX_INDEX_ROW_BYTES = 16 << 10

INDEX_SCHEMA = pa.schema([
    ("key", pa.string()), ("shard", pa.string()), ("offset", pa.int64()), ("size", pa.int64()),
    ("width", pa.int32()), ("height", pa.int32()), ("valid_fraction", pa.float32()),
    ("depth_min", pa.float32()), ("depth_median", pa.float32()), ("depth_max", pa.float32()),
    ("origin", pa.string()), ("split", pa.string()), ("label", pa.int32()),
])


class ManifestError(DefmError):
    pass


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def atomic_write_bytes(path: Path, data: bytes, *, tmp_name: str | None = None) -> None:
    """A set's own files are fsynced before the rename: a crash never leaves a half-written record or manifest.
    ``tmp_name`` keeps writers of one file in different processes (``--part`` runs) off each other's temp file."""
    _atomic_write_bytes(path, data, fsync=True, tmp_name=tmp_name or f".{path.name}.tmp")


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


#: rows per Parquet row group of an index: readers that stream an index (``verify``, ``inspect``, the stream's
#: index build) hold one group at a time
ROW_GROUP_ROWS = 1 << 16


def write_index(path: Path, rows: Iterable[dict] | pa.Table) -> None:
    """Write an index (rows as dicts, or a table of :data:`INDEX_SCHEMA`) atomically."""
    write_index_tables(path, [rows if isinstance(rows, pa.Table) else _table_of_rows(rows)])


def _table_of_rows(rows: Iterable[dict]) -> pa.Table:
    cols: dict[str, list] = {name: [] for name in INDEX_SCHEMA.names}
    for r in rows:
        for name in INDEX_SCHEMA.names:
            cols[name].append(r.get(name))
    return pa.table(cols, schema=INDEX_SCHEMA)


def write_index_tables(path: Path, tables: Iterable[pa.Table], *, tmp_name: str | None = None) -> str:
    """Write the concatenation of ``tables`` (each :data:`INDEX_SCHEMA`, in order) as one index, streamed: one
    row group of :data:`ROW_GROUP_ROWS` rows at a time is in memory, whatever the index's length. The row groups
    depend only on the rows, not on how they were cut into tables. Atomic; returns the file's sha256."""
    import hashlib

    path = Path(path)
    tmp = path.with_name(tmp_name or f".{path.name}.tmp")
    pending: list[pa.Table] = []
    held, groups = 0, 0
    try:
        with pq.ParquetWriter(tmp, INDEX_SCHEMA) as w:
            for t in tables:
                t = t.select(INDEX_SCHEMA.names).cast(INDEX_SCHEMA)
                while t.num_rows:
                    take = min(t.num_rows, ROW_GROUP_ROWS - held)
                    pending.append(t.slice(0, take))
                    held += take
                    t = t.slice(take)
                    if held == ROW_GROUP_ROWS:
                        w.write_table(pa.concat_tables(pending), row_group_size=ROW_GROUP_ROWS)
                        pending, held, groups = [], 0, groups + 1
            if pending or not groups:  # an empty index still has its schema
                w.write_table(pa.concat_tables(pending) if pending else INDEX_SCHEMA.empty_table(),
                              row_group_size=ROW_GROUP_ROWS)
        h = hashlib.sha256()
        with open(tmp, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return h.hexdigest()


def open_index(path: Path | str, *, max_rows: int | None = None) -> pq.ParquetFile:
    """A set's (or a unit's) Parquet index — a URL's from the node's cached copy — opened, nothing read but its
    footer. Raises OSError for something that is not a regular file (a FIFO would block) and ValueError for an
    index of more than ``max_rows`` rows."""
    local = storage.local_copy(path)
    if not local.is_file():
        raise OSError(f"{storage.display(path)}: {'not a regular file' if local.exists() else 'missing'}")
    pf = pq.ParquetFile(local)
    meta = pf.metadata
    if max_rows is not None and meta.num_rows > max_rows:
        raise ValueError(f"{storage.display(path)}: {meta.num_rows} rows, more than the {max_rows} samples "
                         "of its set")
    claimed = sum(meta.row_group(i).total_byte_size for i in range(meta.num_row_groups))
    if claimed > MAX_INDEX_ROW_BYTES * (meta.num_rows + 64):  # (+64: a small index's fixed overhead)
        raise ValueError(f"{storage.display(path)}: its footer claims {claimed} bytes for {meta.num_rows} rows, "
                         f"more than {MAX_INDEX_ROW_BYTES} a row")
    return pf


def read_index(path: Path | str, columns: list[str] | None = None, *, max_rows: int | None = None) -> pa.Table:
    """A whole index (:func:`open_index`'s refusals first), read as one file, without the dataset layer (several
    times faster)."""
    pf = open_index(path, max_rows=max_rows)
    return pf.read(columns=columns, use_threads=pf.metadata.num_rows > _THREADED_ROWS)


#: an index smaller than this is read in this thread: a thread pool's hand-offs cost more than small reads
_THREADED_ROWS = 1 << 20


def iter_index(path: Path | str, columns: list[str], *, max_rows: int | None = None,
               batch_rows: int = ROW_GROUP_ROWS) -> Iterator[pa.Table]:
    """An index in tables of at most ``batch_rows`` rows, in order (:func:`open_index`'s refusals first): what a
    reader of a whole index holds at once, whatever its length."""
    for batch in open_index(path, max_rows=max_rows).iter_batches(batch_size=batch_rows, columns=columns,
                                                                  use_threads=False):
        yield pa.Table.from_batches([batch])


def resolve_set_dir(path: str | os.PathLike) -> Path | str:
    """A set directory, given the directory itself or its manifest.json (a URL stays a string)."""
    if storage.is_remote(path):
        url = storage.check_url(os.fspath(path))
        return str(storage.parent(url)) if url.endswith(".json") else url
    p = storage.local_path(path)
    if p.name.endswith(".json") and p.is_file():  # (the name first: a set folder costs no stat here)
        return p.parent
    return p


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """A set's manifest, checked: the format, field types, and shard and index paths that stay in the set."""
    d = resolve_set_dir(path)
    mp = storage.join(d, MANIFEST_NAME)
    where = storage.display(mp)
    try:
        m = read_json_document(mp, FORMAT_NAME, ManifestError)
    except ManifestError:
        if not storage.exists(mp):
            raise ManifestError(f"{storage.display(d)}: no {MANIFEST_NAME} (not a converted set, or conversion "
                                "unfinished)") from None
        raise
    version = m.get("format_version", 0)
    if not _is_count(version):
        raise ManifestError(f"{where}: format_version {short_repr(version)} is not an integer")
    if version > FORMAT_VERSION:
        raise ManifestError(f"{where}: format_version {m['format_version']} is newer than this tool's {FORMAT_VERSION}")
    _check_fields(m, where)
    return m


_SHA256 = re.compile(r"[0-9a-f]{64}")


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_sha256(v: Any) -> bool:
    return isinstance(v, str) and _SHA256.fullmatch(v) is not None


def safe_relative_path(p: Any) -> bool:
    """A non-empty relative path string without ``..`` or NUL: it cannot leave the folder it is joined to (a
    POSIX path: string tests, as a manifest of 100 000 shards checks one per shard)."""
    if not isinstance(p, str) or not p or "\0" in p:
        return False
    return not p.startswith("/") and ".." not in p.split("/")


def _check_fields(m: dict[str, Any], mp: str) -> None:
    shards = m.get("shards", [])
    if not isinstance(shards, list):
        raise ManifestError(f"{mp}: shards is {type(shards).__name__}, not a list")
    for i, s in enumerate(shards):
        if not isinstance(s, dict):
            raise ManifestError(f"{mp}: shards[{i}] is not an object")
        path = s.get("path")
        if not isinstance(path, str) or not path:
            raise ManifestError(f"{mp}: shards[{i}] has no usable 'path' ({short_repr(path)})")
        if not safe_relative_path(path):
            raise ManifestError(f"{mp}: unsafe shard path {short_repr(path)}")
        for f in ("num_samples", "bytes"):
            if not _is_count(s.get(f)):
                raise ManifestError(f"{mp}: shards[{i}].{f} = {short_repr(s.get(f))} is not a count")
        sha = s.get("sha256")
        if not _is_sha256(sha):
            raise ManifestError(f"{mp}: shards[{i}].sha256 = {short_repr(sha)} is not a sha256 hex digest")
    if not _is_count(m.get("num_samples")):
        raise ManifestError(f"{mp}: num_samples = {short_repr(m.get('num_samples'))} is not a count")
    index = m.get("index", INDEX_NAME)
    if "index_sha256" in m and not _is_sha256(m["index_sha256"]):
        raise ManifestError(f"{mp}: index_sha256 = {short_repr(m['index_sha256'])} is not a sha256 hex digest")
    if not safe_relative_path(index):
        raise ManifestError(f"{mp}: unsafe index path {short_repr(index)}")
    if not isinstance(m.get("source", ""), str):
        raise ManifestError(f"{mp}: source = {short_repr(m.get('source'))} is not a string")


def new_manifest(*, source: str, options: dict, curation_options: dict | None, shards: list[dict],
                 skipped: dict, curation: dict, extra: dict | None = None,
                 index_sha256: str | None = None) -> dict[str, Any]:
    """A manifest; ``index_sha256``, the sha256 of the index file's bytes, is recorded when given (every writer
    of this tool gives it; ``verify`` checks it; sets written before it was recorded have none)."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "record_version": RECORD_VERSION,
        "tool_version": __version__,
        "source": source,
        "options": options,
        "curation_options": curation_options or {},
        "created": utc_now(),
        "num_samples": sum(s["num_samples"] for s in shards),
        "total_bytes": sum(s["bytes"] for s in shards),
        "shards": shards,
        "skipped": skipped,
        "curation": curation,
        "index": INDEX_NAME,
        **({"index_sha256": index_sha256} if index_sha256 is not None else {}),
        **(extra or {}),
    }


def merge_skips(into: dict, other: dict) -> dict:
    for reason, v in other.items():
        slot = into.setdefault(reason, {"count": 0, "examples": []})
        slot["count"] += v["count"]
        for ex in v["examples"]:
            if len(slot["examples"]) < MAX_EXAMPLES:
                slot["examples"].append(ex)
    return into


def merge_curation(into: dict, other: dict) -> dict:
    into["kept"] = into.get("kept", 0) + other.get("kept", 0)
    dropped = into.setdefault("dropped", {})
    for reason, n in other.get("dropped", {}).items():
        dropped[reason] = dropped.get(reason, 0) + n
    return into
