"""``shard``'s first pass: each input shard read once, hashed, every sample validated and decoded.

One task per input shard (:func:`scan_input`), run here, in workers or on Ray (:mod:`.passes`). The one read of
the shard hashes it (its sha256 and size go back to the driver, which refuses a damaged input) and decodes every
sample through the readers' validator; what a sample that passes needs later — its key and byte range, how many
bytes it takes in a new shard, whether its bytes are already exactly what a new shard holds, its seeded hash,
its index columns — goes to ``<scan>/<i>.arrow``, one Arrow file per input shard. Nothing per sample stays in
memory beyond the shard. A remote shard is copied to ``<spool>/<i>.tar`` by the same read, so the second pass
copies from the local copy instead of reading the object again.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .. import storage
from ..convert.units import index_row
from ..format.manifest import INDEX_SCHEMA
from ..format.shards import member_bytes, sample_size_estimate
from ..util import seeded_hash64
from .passes import file_identity
from .reader import ReadErrors, ShardRead, scan_shard

SCAN_DIR = "scan"
SPOOL_DIR = "spool"
#: the index columns a sample carries into the new set (its shard, offset and size are the new set's)
CARRIED = [n for n in INDEX_SCHEMA.names if n not in ("shard", "offset", "size")]
SCAN_SCHEMA = pa.schema([INDEX_SCHEMA.field(n) for n in CARRIED] + [
    ("src_offset", pa.int64()), ("src_size", pa.int64()),
    ("out_size", pa.int64()),  # len(member_bytes): what the sample adds to a shard
    ("estimate", pa.int64()),  # sample_size_estimate: what the shard cut counts for it
    ("canonical", pa.bool_()),  # its bytes in the input are exactly member_bytes: copied as they are
    ("hash", pa.uint64()),  # seeded_hash64(seed, key): the split and the subsample rank by it
])


@dataclass(frozen=True)
class ScanJob:
    work: str  # the pass's work folder (scan/ and spool/ are in it)
    seed: int


def scan_path(work: str | Path, i: int) -> Path:
    return Path(work) / SCAN_DIR / f"{i:06d}.arrow"


def spool_path(work: str | Path, i: int) -> Path:
    return Path(work) / SPOOL_DIR / f"{i:06d}.tar"


def scan_input(job: ScanJob, task: tuple[int, str]) -> dict[str, Any]:
    """Input shard ``i`` at ``location``: its size and sha256, what its samples' reads counted, and its samples'
    table (written to :func:`scan_path`). A missing or unreadable shard has neither size nor sha256."""
    i, location = task
    identity = file_identity(location)
    remote = storage.is_remote(location)
    state = "ok"
    if not storage.exists(location):
        state = "missing"
    elif not remote and not Path(location).is_file():
        state = "not a regular file"
    out = scan_path(job.work, i)
    out.parent.mkdir(parents=True, exist_ok=True)
    spool = spool_path(job.work, i)
    copy = raw = None
    if remote and state == "ok":
        spool.parent.mkdir(parents=True, exist_ok=True)
        copy = raw = open(spool.with_name(f".{spool.name}.tmp"), "w+b", buffering=0)
    elif state == "ok":  # else the scan counts why it cannot read the shard
        try:
            raw = open(location, "rb", buffering=0)
        except OSError:
            pass
    errors = ReadErrors()
    read = ShardRead(copy_to=copy)
    cols: dict[str, list] = {n: [] for n in SCAN_SCHEMA.names}
    try:
        for ss in scan_shard(location, errors=errors, read=read):
            if ss.sample is None:
                continue
            t = ss.tar
            blob = member_bytes(t.key, t.members)
            canonical = raw is not None and len(blob) == t.size and os.pread(raw.fileno(), t.size, t.offset) == blob
            for k, v in index_row(ss.sample["meta"]).items():
                cols[k].append(v)
            cols["key"].append(t.key)
            cols["src_offset"].append(t.offset)
            cols["src_size"].append(t.size)
            cols["out_size"].append(len(blob))
            cols["estimate"].append(sample_size_estimate(t.members))
            cols["canonical"].append(canonical)
            cols["hash"].append(seeded_hash64(job.seed, t.key))
    finally:
        if raw is not None:
            raw.close()
    if copy is not None:
        tmp = spool.with_name(f".{spool.name}.tmp")
        if read.sha256 is not None:
            tmp.replace(spool)
        else:
            tmp.unlink(missing_ok=True)
    table = pa.table(cols, schema=SCAN_SCHEMA)
    tmp = out.with_name(f".{out.name}.tmp")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, SCAN_SCHEMA) as w:
        w.write_table(table)
    tmp.replace(out)
    if state == "ok" and read.sha256 is None:
        state = "unreadable"
    return {"identity": identity, "state": state, "size": read.size, "sha256": read.sha256, "rows": table.num_rows,
            "errors": errors.to_json()}


def read_scan(work: str | Path, i: int, columns: list[str] | None = None) -> pa.Table:
    """Input shard ``i``'s samples table (memory-mapped; ``columns`` only, if given)."""
    t = pa.ipc.open_file(pa.memory_map(str(scan_path(work, i)))).read_all()  # the mapping lives with the table
    return t.select(columns) if columns is not None else t


def column(work: str | Path, starts: np.ndarray, name: str, dtype: Any) -> np.ndarray:
    """One column of every input shard's table, in input order (``starts``: each table's first row, and the
    total last): a numpy array of 8 bytes a sample for the integer columns, never a Python object per sample.
    Each table's mapping is let go as soon as its column is copied out: thousands alive at once would hold their
    pages too."""
    out = np.empty(int(starts[-1]), dtype)
    for i in range(len(starts) - 1):
        out[starts[i]:starts[i + 1]] = read_scan(work, i, [name]).column(0).to_numpy()
    return out


def merged_errors(results: list[dict[str, Any]]) -> ReadErrors:
    """What the tasks' reads counted, merged in input order (examples: the first of each reason, as one read of
    every shard in turn would keep)."""
    errors = ReadErrors()
    for r in results:
        e = r["errors"]
        for reason, n in e["counts"].items():
            errors.counts[reason] += n
            ex = errors.examples.setdefault(reason, [])
            ex.extend(e["examples"].get(reason, [])[:max(0, 5 - len(ex))])
    return errors
