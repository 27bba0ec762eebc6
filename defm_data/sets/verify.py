"""``verify``: recount, rehash and decode every sample of a set, and check the index against the shards.

Any mismatch is a failure: a shard's size or sha256 against the manifest, a sample that fails the record
validator or does not decode, a record whose valid fraction, minimum or maximum is not what its depth decodes
to, and every ``index.parquet`` row against the tar itself — the same samples in the same order, each
at the row's offset with the row's size and key, its other columns equal to what the record says.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..convert.units import index_row
from ..format.manifest import INDEX_NAME, INDEX_SCHEMA, ManifestError, load_manifest, read_index, resolve_set_dir
from ..format.sample import depth_summary
from ..format.shards import sha256_file
from .. import storage
from .reader import IndexRow, ReadErrors, scan_shard

_MAX_ROW_PROBLEMS = 5  # per shard: the first few index disagreements are listed, then a count
_FLOAT_COLUMNS = ("valid_fraction", "depth_min", "depth_median", "depth_max")


@dataclass
class VerifyReport:
    set_dir: Path | str
    shards_checked: int = 0
    samples_checked: int = 0
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _read_index(path: Path, rep: VerifyReport, max_rows: int) -> dict[str, list[dict[str, Any]]] | None:
    """Index rows by shard, each shard's rows sorted by offset; None (and a problem) if unreadable."""
    try:
        t = read_index(path, max_rows=max_rows)
    except (OSError, ValueError, pa.ArrowException) as e:
        rep.problems.append(f"{path}: unreadable ({e})")
        return None
    missing = [n for n in INDEX_SCHEMA.names if n not in t.column_names]
    if missing:
        rep.problems.append(f"{path}: missing columns {missing}")
        return None
    try:
        t = t.select(INDEX_SCHEMA.names).cast(INDEX_SCHEMA)
    except (ValueError, pa.ArrowException) as e:
        rep.problems.append(f"{path}: columns of the wrong type ({e})")
        return None
    by_shard: dict[str, list[dict[str, Any]]] = {}
    for r in t.to_pylist():
        by_shard.setdefault(r["shard"], []).append(r)
    for rows in by_shard.values():
        rows.sort(key=lambda r: (r["offset"] is None, r["offset"] or 0))
    dup = [k for k, n in Counter(t.column("key").to_pylist()).items() if n > 1]
    if dup:
        rep.problems.append(f"{path}: {len(dup)} keys appear in more than one row (e.g. {dup[0]!r})")
    return by_shard


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return a is not None and b is not None and np.float32(a) == np.float32(b)
    return a == b


def _sample_problems(sample: dict[str, Any], row: dict[str, Any] | None) -> list[str]:
    """What is wrong with one decoded sample: its record's summary against its depth, its index row."""
    out = []
    meta, depth = sample["meta"], sample["depth"]
    if not np.isfinite(depth).all() or (depth < 0).any():
        out.append("has non-finite or negative depth")
    for f, v in depth_summary(depth, median=False).items():  # the median would cost more than the decode
        if not math.isclose(v, meta[f], rel_tol=1e-9, abs_tol=0.0):
            out.append(f"{f} decodes to {v:.9g}, record says {meta[f]!r}")
    if row is not None:
        expected = index_row(meta)
        bad = [c for c, v in expected.items() if not _same(v, row.get(c))]
        if bad:
            out.append(f"index row disagrees with the record in {bad}")
    return out


def _check_shard(sp: Path, s: dict, rows: list[dict[str, Any]] | None, rep: VerifyReport) -> int:
    """Decode one shard and compare it with its index rows (None: no usable index); returns the number of
    samples that decoded."""
    errors = ReadErrors()
    hints = None if rows is None else [IndexRow(r["key"], r["offset"], r["size"]) for r in rows
                                       if r["key"] is not None and r["offset"] is not None and r["size"] is not None]
    rows = rows or []
    found = []
    decoded = 0
    by_range = {(r["key"], r["offset"], r["size"]): r for r in rows}
    for ss in scan_shard(sp, errors=errors, rows=hints):
        t = ss.tar
        found.append((t.key, t.offset, t.size))
        if ss.sample is None:
            continue
        decoded += 1
        for p in _sample_problems(ss.sample, by_range.get((t.key, t.offset, t.size))):
            rep.problems.append(f"{sp}: {t.key}: {p}")
    for reason, n in errors.counts.items():
        rep.problems.append(f"{sp}: {n} × {reason} ({errors.examples[reason][0]})")
    if len(found) != s["num_samples"]:
        rep.problems.append(f"{sp}: {len(found)} samples in the tar, manifest says {s['num_samples']}")
    if decoded != len(found):
        rep.problems.append(f"{sp}: {len(found) - decoded} of {len(found)} samples do not decode")
    indexed = [(r["key"], r["offset"], r["size"]) for r in rows]
    if hints is not None and indexed != found:
        diffs = [f"index {a} vs tar {b}" for a, b in zip(indexed, found) if a != b]
        if len(indexed) != len(found):
            diffs.append(f"{len(indexed)} index rows, {len(found)} samples in the tar")
        more = f" (+{len(diffs) - _MAX_ROW_PROBLEMS} more)" if len(diffs) > _MAX_ROW_PROBLEMS else ""
        rep.problems.append(f"{sp}: index rows (key, offset, size) differ from the tar: "
                            f"{'; '.join(diffs[:_MAX_ROW_PROBLEMS])}{more}")
    return decoded


def verify_set(path: str | Path, *, decode: bool = True, progress: bool = False) -> VerifyReport:
    d = resolve_set_dir(path)
    rep = VerifyReport(d)
    try:
        m = load_manifest(d)
    except ManifestError as e:
        rep.problems.append(str(e))
        return rep
    idx_path = storage.join(d, m.get("index", INDEX_NAME))
    by_shard: dict[str, list[dict[str, Any]]] | None = None
    if storage.exists(idx_path):
        by_shard = _read_index(idx_path, rep, m["num_samples"])
        if by_shard is not None:
            n_rows = sum(len(v) for v in by_shard.values())
            if n_rows != m["num_samples"]:
                rep.problems.append(f"{idx_path}: {n_rows} rows, manifest says {m['num_samples']} samples")
            unknown = sorted(set(by_shard) - {s["path"] for s in m["shards"]}, key=str)
            if unknown:
                rep.problems.append(f"{idx_path}: rows name shards the manifest does not list: {unknown[:3]}")
    else:
        rep.problems.append(f"{idx_path}: missing")
    total = 0
    shards = m["shards"]
    it = shards
    if progress:
        from tqdm import tqdm

        it = tqdm(shards, desc="verify", unit="shard")
    for s in it:
        sp = storage.join(d, s["path"])
        rep.shards_checked += 1
        if not storage.exists(sp):
            rep.problems.append(f"{sp}: missing")
            continue
        if not storage.is_remote(sp) and not Path(sp).is_file():  # also keeps a FIFO or a device from being read
            rep.problems.append(f"{sp}: not a regular file")
            continue
        size = storage.size_of(sp)
        if size != s["bytes"]:
            rep.problems.append(f"{sp}: {size} bytes, manifest says {s['bytes']}")
        digest = sha256_file(sp)
        if digest != s["sha256"]:
            rep.problems.append(f"{sp}: sha256 {digest[:12]}…, manifest says {s['sha256'][:12]}…")
        if decode:
            total += _check_shard(sp, s, None if by_shard is None else by_shard.get(s["path"], []), rep)
    rep.samples_checked = total
    if decode and total != m["num_samples"]:
        rep.problems.append(f"{d}: {total} samples decoded, manifest says {m['num_samples']}")
    return rep
