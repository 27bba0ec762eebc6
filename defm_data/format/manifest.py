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
from .record import RECORD_VERSION
from ..errors import DefmError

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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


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


def read_index(path: Path) -> pa.Table:
    return pq.read_table(path)


def resolve_set_dir(path: str | os.PathLike) -> Path:
    """A set directory, given the directory itself or its manifest.json."""
    p = Path(path)
    if p.is_file() and p.name.endswith(".json"):
        return p.parent
    return p


def load_manifest(path: str | os.PathLike) -> dict[str, Any]:
    d = resolve_set_dir(path)
    mp = d / MANIFEST_NAME
    if not mp.exists():
        raise ManifestError(f"{d}: no {MANIFEST_NAME} (not a converted set, or conversion unfinished)")
    try:
        m = json.loads(mp.read_text())
    except json.JSONDecodeError as e:
        raise ManifestError(f"{mp}: not valid JSON ({e})") from e
    if m.get("format") != FORMAT_NAME:
        raise ManifestError(f"{mp}: format is {m.get('format')!r}, expected {FORMAT_NAME!r}")
    if int(m.get("format_version", 0)) > FORMAT_VERSION:
        raise ManifestError(f"{mp}: format_version {m['format_version']} is newer than this tool's {FORMAT_VERSION}")
    for s in m.get("shards", []):
        sp = Path(s["path"])
        if sp.is_absolute() or ".." in sp.parts:
            raise ManifestError(f"{mp}: unsafe shard path {s['path']!r}")
    return m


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
