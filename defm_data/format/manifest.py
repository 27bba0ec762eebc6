"""A converted set: its ``manifest.json`` and Parquet per-sample index.

manifest.json::

    {"format": "defm-depth-shards", "format_version": 1, "tool_version": "...", "source": "redwood",
     "options": {...}, "curation_options": {...}, "created": "2026-...Z", "num_samples": N,
     "shards": [{"path", "num_samples", "bytes", "sha256", "first_key", "last_key"}, ...],
     "skipped": {"reason": {"count": n, "examples": ["file: why", ...]}},
     "curation": {"kept": n, "dropped": {"reason": n}},
     "index": "index.parquet", "record_version": 1}
"""
from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any, Iterable

import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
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


def write_index(path: Path, rows: Iterable[dict]) -> None:
    cols: dict[str, list] = {name: [] for name in INDEX_SCHEMA.names}
    for r in rows:
        for name in INDEX_SCHEMA.names:
            cols[name].append(r.get(name))
    table = pa.table(cols, schema=INDEX_SCHEMA)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def read_index(path: Path | str, columns: list[str] | None = None, *, max_rows: int | None = None) -> pa.Table:
    """A set's (or a unit's) Parquet index — a URL's from the node's cached copy — read as one file, without the
    dataset layer (several times faster).

    Raises OSError for something that is not a regular file (a FIFO would block) and ValueError, before
    reading any column, for an index of more than ``max_rows`` rows.
    """
    local = storage.local_copy(path)
    if not local.is_file():
        raise OSError(f"{storage.display(path)}: {'not a regular file' if local.exists() else 'missing'}")
    pf = pq.ParquetFile(local)
    if max_rows is not None and pf.metadata.num_rows > max_rows:
        raise ValueError(f"{storage.display(path)}: {pf.metadata.num_rows} rows, more than the {max_rows} samples "
                         "of its set")
    return pf.read(columns=columns)


def resolve_set_dir(path: str | os.PathLike) -> Path | str:
    """A set directory, given the directory itself or its manifest.json (a URL stays a string)."""
    if storage.is_remote(path):
        url = storage.check_url(os.fspath(path))
        return str(storage.parent(url)) if url.endswith(".json") else url
    p = storage.local_path(path)
    if p.is_file() and p.name.endswith(".json"):
        return p.parent
    return p


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """A set's manifest, checked: the format, field types, and shard and index paths that stay in the set."""
    d = resolve_set_dir(path)
    mp = storage.join(d, MANIFEST_NAME)
    where = storage.display(mp)
    if not storage.exists(mp):
        raise ManifestError(f"{storage.display(d)}: no {MANIFEST_NAME} (not a converted set, or conversion unfinished)")
    if not storage.is_remote(mp) and not Path(mp).is_file():
        raise ManifestError(f"{where}: not a regular file")
    m = read_json_document(mp, FORMAT_NAME, ManifestError)
    version = m.get("format_version", 0)
    if not _is_count(version):
        raise ManifestError(f"{where}: format_version {version!r} is not an integer")
    if version > FORMAT_VERSION:
        raise ManifestError(f"{where}: format_version {m['format_version']} is newer than this tool's {FORMAT_VERSION}")
    _check_fields(m, where)
    return m


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def safe_relative_path(p: Any) -> bool:
    """A non-empty relative path string without ``..`` or NUL: it cannot leave the folder it is joined to."""
    if not isinstance(p, str) or not p or "\0" in p:
        return False
    pp = Path(p)
    return not pp.is_absolute() and ".." not in pp.parts


def _check_fields(m: dict[str, Any], mp: str) -> None:
    shards = m.get("shards", [])
    if not isinstance(shards, list):
        raise ManifestError(f"{mp}: shards is {type(shards).__name__}, not a list")
    for i, s in enumerate(shards):
        if not isinstance(s, dict):
            raise ManifestError(f"{mp}: shards[{i}] is not an object")
        path = s.get("path")
        if not isinstance(path, str) or not path:
            raise ManifestError(f"{mp}: shards[{i}] has no usable 'path' ({path!r})")
        if not safe_relative_path(path):
            raise ManifestError(f"{mp}: unsafe shard path {path!r}")
        for f in ("num_samples", "bytes"):
            if not _is_count(s.get(f)):
                raise ManifestError(f"{mp}: shards[{i}].{f} = {s.get(f)!r} is not a count")
        sha = s.get("sha256")
        if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
            raise ManifestError(f"{mp}: shards[{i}].sha256 = {sha!r} is not a sha256 hex digest")
    if not _is_count(m.get("num_samples")):
        raise ManifestError(f"{mp}: num_samples = {m.get('num_samples')!r} is not a count")
    index = m.get("index", INDEX_NAME)
    if not safe_relative_path(index):
        raise ManifestError(f"{mp}: unsafe index path {index!r}")
    if not isinstance(m.get("source", ""), str):
        raise ManifestError(f"{mp}: source = {m.get('source')!r} is not a string")


def new_manifest(*, source: str, options: dict, curation_options: dict | None, shards: list[dict],
                 skipped: dict, curation: dict, extra: dict | None = None) -> dict[str, Any]:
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
