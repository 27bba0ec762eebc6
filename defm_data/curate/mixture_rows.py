"""The mixture's rows while an embeddings entry is built (:mod:`defm_data.curate.store`): every set's index rows in
mixture order, into per-row arrays memory-mapped in the entry's temporary folder (source, valid fraction, status,
and for the alignment the key digest, its usability and the shard), the keys into an Arrow IPC file; the (N, D)
vectors file, written with ``pwrite``; and the last pass, which gives NaN and zero vectors their status."""
from __future__ import annotations

import contextlib
import mmap
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..format.manifest import INDEX_NAME, open_index
from ..stream.index import key_digests
from .parquet_input import MAX_ROW_GROUP_BYTES
from .store_manifest import StoreError

#: index rows read (and written into the entry) at once
CHUNK_ROWS = 65536
#: read vectors are dropped from memory this often
RELEASE_BYTES = 1 << 26
STATUS_OK, STATUS_NONE, STATUS_NONFINITE, STATUS_ZERO = 0, 1, 2, 3


class MixtureRows:
    """The mixture's rows while an entry is built: per-row arrays (memory-mapped in the temporary folder)."""

    def __init__(self, tmp: Path, n: int):
        def mm(name: str, dtype: Any, fill: Any = None) -> np.ndarray:
            a = np.lib.format.open_memmap(str(tmp / name), mode="w+", dtype=dtype, shape=(n,))
            if fill is not None:
                a[:] = fill
            return a

        self.n = n
        self.source_id = mm("source_id.npy", np.int32)
        self.valid_fraction = mm("valid_fraction.npy", np.float32)
        self.status = mm("status.npy", np.uint8, STATUS_NONE)
        self.digest = mm(".digest.npy", np.uint64)
        self.usable = mm(".usable.npy", np.bool_)
        self.shard = mm(".shard.npy", np.int32)
        self.keys: pa.ChunkedArray | None = None
        self.sets: list[tuple[int, int, int, int]] = []  # (source, set, first row, end row)

    def keys_at(self, rows: np.ndarray) -> pa.Array:
        assert self.keys is not None
        got = self.keys.take(pa.array(np.asarray(rows, np.int64)))
        return pa.concat_arrays(got.chunks) if isinstance(got, pa.ChunkedArray) else got


def index_file(loc: Any, m: Mapping[str, Any]) -> tuple[str, pq.ParquetFile]:
    """A set's index opened by the format's reader (its row and byte bounds), with the row groups this module
    reads whole bounded too."""
    ip = storage.join(loc, m.get("index", INDEX_NAME))
    where = storage.display(ip)
    try:
        pf = open_index(ip, max_rows=int(m["num_samples"]))
    except (OSError, storage.StorageError, pa.ArrowException) as e:  # ArrowInvalid first: also a ValueError
        raise StoreError(f"{where}: cannot read the set's index ({str(e)[:200]})") from None
    except ValueError as e:  # open_index's bounds (its message names the file)
        raise StoreError(str(e)) from None
    md = pf.metadata
    for g in range(md.num_row_groups):
        if md.row_group(g).total_byte_size > MAX_ROW_GROUP_BYTES:
            raise StoreError(f"{where}: row group {g} is {md.row_group(g).total_byte_size} bytes; too large to read")
    if "key" not in pf.schema_arrow.names or "shard" not in pf.schema_arrow.names:
        raise StoreError(f"{where}: no key or shard column (not a set's index)")
    return where, pf


def read_index_rows(tmp: Path, index_files: list[list[tuple[str, pq.ParquetFile, list[str]]]], n: int) -> MixtureRows:
    """Every set's index rows, in mixture order, into the per-row arrays and ``keys.arrow``."""
    rows = MixtureRows(tmp, n)
    schema = pa.schema([("key", pa.string())])
    pos = 0
    with pa.OSFile(str(tmp / "keys.arrow"), "wb") as sink, pa.ipc.new_file(sink, schema) as writer:
        for si, sets in enumerate(index_files):
            for ti, (where, pf, shard_names) in enumerate(sets):
                first = pos
                cols = [c for c in ("key", "shard", "valid_fraction") if c in pf.schema_arrow.names]
                names = pa.array(shard_names, pa.string())
                for rb in pf.iter_batches(batch_size=CHUNK_ROWS, columns=cols):
                    k = len(rb)
                    try:
                        keys = rb.column("key").cast(pa.string())
                        shard = pc.index_in(rb.column("shard").cast(pa.string()), value_set=names)
                    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
                        raise StoreError(f"{where}: key and shard must be strings ({e})") from None
                    writer.write_batch(pa.record_batch([keys], schema=schema))
                    d, ok = key_digests(keys)
                    rows.digest[pos:pos + k], rows.usable[pos:pos + k] = d, ok
                    rows.shard[pos:pos + k] = np.asarray(pc.fill_null(shard, -1).to_numpy(zero_copy_only=False))
                    rows.source_id[pos:pos + k] = si
                    if "valid_fraction" in cols:
                        vf = pc.cast(rb.column("valid_fraction"), pa.float32(), safe=False)
                        rows.valid_fraction[pos:pos + k] = pc.fill_null(vf, np.nan).to_numpy(zero_copy_only=False)
                    else:
                        rows.valid_fraction[pos:pos + k] = np.nan
                    pos += k
                rows.sets.append((si, ti, first, pos))
    assert pos == n
    rows.keys = pa.ipc.open_file(pa.memory_map(str(tmp / "keys.arrow"))).read_all().column("key")
    return rows


class VectorFile:
    """The (N, D) ``.npy`` being built, written row by row with ``pwrite``: a memory map written at scattered rows
    would bring its neighbouring pages into this process's resident set (the kernel maps 64 KiB around each
    fault), so an import in random order would hold the whole matrix."""

    def __init__(self, path: Path, n: int, dim: int, dtype: str):
        m = np.lib.format.open_memmap(str(path), mode="w+", dtype=dtype, shape=(n, dim))  # header, sparse size
        self.offset, self.dtype, self.dim = int(m.offset), np.dtype(dtype), dim
        del m
        self.row_bytes = dim * self.dtype.itemsize
        self.fd = os.open(path, os.O_RDWR)

    def write_rows(self, rows: np.ndarray, values: np.ndarray) -> None:
        """``values[i]`` into row ``rows[i]``; ``rows`` sorted, so runs of consecutive rows go in one call."""
        data = np.ascontiguousarray(values, dtype=self.dtype)
        breaks = np.flatnonzero(np.diff(rows) != 1) + 1
        starts = np.concatenate([[0], breaks])
        ends = np.concatenate([breaks, [len(rows)]])
        view, size = memoryview(data.reshape(-1).view(np.uint8)), self.row_bytes
        for a, b in zip(starts.tolist(), ends.tolist()):
            os.pwrite(self.fd, view[a * size:b * size], self.offset + int(rows[a]) * size)

    def close(self) -> None:
        os.fsync(self.fd)
        os.close(self.fd)


def release_pages(a: np.ndarray) -> None:
    """Write a memory map's dirty pages to its file and drop them from this process's resident set."""
    mm = getattr(a, "_mmap", None)
    if isinstance(a, np.memmap) and mm is not None:
        a.flush()
        with contextlib.suppress(OSError, ValueError, AttributeError):
            mm.madvise(mmap.MADV_DONTNEED)


def mark_unusable(vectors: np.ndarray, status: np.ndarray) -> None:
    """NaN / inf rows become nonfinite, all-zero rows zero; both, and rows without an embedding, hold zeros."""
    step = max(CHUNK_ROWS, RELEASE_BYTES // max(1, vectors.shape[1] * vectors.itemsize) // 4)
    for a in range(0, len(status), CHUNK_ROWS):
        if a and a % step < CHUNK_ROWS:
            release_pages(vectors)
        b = min(a + CHUNK_ROWS, len(status))
        v, st = vectors[a:b], status[a:b]
        ok = st == STATUS_OK
        nonfinite = ok & ~np.isfinite(v).all(axis=1)
        zero = ok & ~nonfinite & ~(v != 0).any(axis=1)
        st[nonfinite], st[zero] = STATUS_NONFINITE, STATUS_ZERO
        if nonfinite.any():
            v[nonfinite] = 0


__all__ = ["CHUNK_ROWS", "MixtureRows", "VectorFile", "index_file", "mark_unusable", "read_index_rows",
           "release_pages"]
