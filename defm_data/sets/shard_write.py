"""``shard``'s second pass: every new shard written on its own, from the first pass's tables, then the index and
the manifest.

The layout (:mod:`.shard_layout`) says which input rows go into new shard ``j``, in order; the task
(:func:`write_shard`) copies their bytes from the input shards (or the local copies of remote ones) with ranged
reads: a sample whose bytes are already exactly a new shard's member bytes (a set this tool wrote) is copied as
it is, several neighbours in one read; any other is parsed and written with the fixed tar headers. No sample is
decoded again. The shard's index rows go to ``<build>/<j>.arrow``; :func:`finish_set` streams them into the new
``index.parquet`` and writes the manifest with the index's sha256. So the shards are the bytes one
:class:`~defm_data.format.shards.ShardSink` writes, whatever the workers.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pyarrow as pa

from ..format import manifest as mf
from ..format.shards import TarShard, member_bytes
from ..format.tarscan import parse_sample
from .reader import KNOWN_MEMBERS
from .shard_scan import CARRIED, read_scan

LAYOUT_DIR = "layout"
FRAGMENTS_DIR = "rows"  # in a build folder: each new shard's index rows
#: the most bytes one read of neighbouring samples takes
_READ_BYTES = 8 << 20
_KEEP = frozenset(KNOWN_MEMBERS)


def layout_paths(work: str | Path, role: str) -> tuple[Path, Path, Path]:
    """(rows, cuts, input starts) of role ``role``: the input rows in output order, the first row of each new shard
    (and their number, last), and the first row of each input shard."""
    d = Path(work) / LAYOUT_DIR
    return d / f"{role}-rows.npy", d / f"{role}-cuts.npy", d / "input-starts.npy"


def save_layout(work: str | Path, role: str, rows: np.ndarray, cuts: np.ndarray, input_starts: np.ndarray) -> None:
    for path, a in zip(layout_paths(work, role), (rows, cuts, input_starts)):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.tmp.npy")
        np.save(tmp, a)
        tmp.replace(path)


@dataclass(frozen=True)
class BuildJob:
    work: str
    role: str
    out_dir: str  # where the new shards go (the staging folder)
    prefix: str
    sources: tuple[str, ...]  # each input shard's local file (a remote one's copy)
    build_dir: str  # each new shard's index rows


def fragment_path(build_dir: str | Path, j: int) -> Path:
    return Path(build_dir) / f"{j:06d}.arrow"


def shard_name(prefix: str, j: int) -> str:
    return f"{prefix}-{j:04d}.tar"


def _runs(inp: np.ndarray) -> Iterator[tuple[int, int]]:
    """[a, b) runs of equal input shard (the rows come in input order)."""
    cuts = np.flatnonzero(np.diff(inp)) + 1
    yield from zip(np.r_[0, cuts].tolist(), np.r_[cuts, len(inp)].tolist())


def write_shard(job: BuildJob, j: int) -> dict[str, Any]:
    """New shard ``j``: its samples' bytes from the inputs, its index rows; returns its manifest entry."""
    rows_p, cuts_p, starts_p = layout_paths(job.work, job.role)
    cuts = np.load(cuts_p, mmap_mode="r")
    rows = np.asarray(np.load(rows_p, mmap_mode="r")[int(cuts[j]):int(cuts[j + 1])])
    starts = np.load(starts_p)
    inp = np.searchsorted(starts, rows, side="right") - 1
    local = rows - starts[inp]
    shard = TarShard(Path(job.out_dir), shard_name(job.prefix, j))
    parts: list[pa.Table] = []
    try:
        for a, b in _runs(inp):
            i = int(inp[a])
            t = read_scan(job.work, i).take(pa.array(local[a:b]))
            offsets, sizes = [], []
            for key, blob in _blobs(job.sources[i], t):
                offsets.append(shard.bytes)
                sizes.append(len(blob))
                shard.add_raw(key, blob)
            carried = t.select(CARRIED)
            parts.append(carried.append_column("shard", pa.array([shard.name] * len(offsets), pa.string()))
                         .append_column("offset", pa.array(offsets, pa.int64()))
                         .append_column("size", pa.array(sizes, pa.int64())))
        info = shard.close()
    except BaseException:
        shard.abort()
        raise
    table = (pa.concat_tables(parts) if parts else mf.INDEX_SCHEMA.empty_table()).select(mf.INDEX_SCHEMA.names)
    frag = fragment_path(job.build_dir, j)
    frag.parent.mkdir(parents=True, exist_ok=True)
    tmp = frag.with_name(f".{frag.name}.tmp")
    with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, table.schema) as w:
        w.write_table(table.cast(mf.INDEX_SCHEMA))
    tmp.replace(frag)
    return info.to_json()


def _blobs(source: str, t: pa.Table) -> Iterator[tuple[str, bytes | memoryview]]:
    """``(key, member bytes)`` of the rows of ``t`` from the input file ``source``: neighbouring samples whose
    bytes are already canonical in one read; the others parsed and rewritten with our headers."""
    keys = t.column("key").to_pylist()
    off = t.column("src_offset").to_numpy()
    size = t.column("src_size").to_numpy()
    canonical = t.column("canonical").to_numpy(zero_copy_only=False)
    fd = os.open(source, os.O_RDONLY)
    try:
        k = 0
        while k < len(keys):
            if not canonical[k]:
                key, members = parse_sample(os.pread(fd, int(size[k]), int(off[k])), _KEEP, source)
                yield keys[k], member_bytes(key, members)
                k += 1
                continue
            end, span = k + 1, int(size[k])
            while (end < len(keys) and canonical[end] and off[end] == off[end - 1] + size[end - 1]
                   and span + size[end] <= _READ_BYTES):
                span += int(size[end])
                end += 1
            data = memoryview(os.pread(fd, span, int(off[k])))
            pos = 0
            for m in range(k, end):
                yield keys[m], data[pos:pos + int(size[m])]
                pos += int(size[m])
            k = end
    finally:
        os.close(fd)


def finish_set(out_dir: Path, build_dir: str | Path, shards: list[dict[str, Any]], *, source: str, options: dict,
               skipped: dict, extra: dict, dropped: dict[str, int] | None = None) -> dict[str, Any]:
    """The new set's index (its shards' rows, streamed in order) and then its manifest, in ``out_dir``;
    ``dropped``: its curation's samples left out by reason (a selection's)."""
    sha = mf.write_index_tables(out_dir / mf.INDEX_NAME, (_read_fragment(build_dir, j) for j in range(len(shards))))
    man = mf.new_manifest(source=source, options=options, curation_options=None, shards=shards, skipped=skipped,
                          curation={"kept": sum(s["num_samples"] for s in shards), "dropped": dict(dropped or {})},
                          extra=extra,
                          index_sha256=sha)
    mf.atomic_write_json(out_dir / mf.MANIFEST_NAME, man)
    return man


def _read_fragment(build_dir: str | Path, j: int) -> pa.Table:
    return pa.ipc.open_file(pa.memory_map(str(fragment_path(build_dir, j)))).read_all()
