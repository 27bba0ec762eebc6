"""Reading embeddings from Parquet safely: a store's parts and imported files alike.

Every file is untrusted. Before any column is read, its footer is checked: a regular file, rows no more than the
caller allows, row groups of bounded size, the columns ``source`` and ``key`` (strings) and ``embedding`` (a list,
fixed-size or not, of float16, float32 or float64) and, from the column statistics every Parquet writer records,
at most :data:`~defm_data.curate.store_manifest.MAX_DIM` values per row. Then rows come in batches of bounded size,
each checked: one dimension for the whole file, no null key. A refusal names the file and the reason.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .store_manifest import MAX_DIM, StoreError

#: the largest row group read (uncompressed bytes): one row group is held in memory at a time
MAX_ROW_GROUP_BYTES = 1 << 30
REQUIRED = ("source", "key", "embedding")
_FLOATS = {pa.float16(): np.float16, pa.float32(): np.float32, pa.float64(): np.float64}


@dataclass(frozen=True)
class EmbeddingFile:
    """An opened, checked Parquet file of embeddings."""

    path: Path
    file: pq.ParquetFile
    num_rows: int
    dim: int | None  # fixed by the schema (fixed-size list), else found in the first row
    value_type: pa.DataType


def _string_type(t: pa.DataType) -> bool:
    return pa.types.is_string(t) or pa.types.is_large_string(t) or (
        pa.types.is_dictionary(t) and (pa.types.is_string(t.value_type) or pa.types.is_large_string(t.value_type)))


def open_embeddings(path: str | os.PathLike, *, max_rows: int, source: pa.NativeFile | None = None,
                    limit: str = "") -> EmbeddingFile:
    """Open ``path`` (or the bytes in ``source``, read from it) and check its footer (see the module docstring);
    ``limit`` says what ``max_rows`` is, for the refusal."""
    path = Path(path)
    if source is None:
        if not path.is_file():
            raise StoreError(f"{path}: {'not a regular file' if path.exists() else 'no such file'}")
    try:
        pf = pq.ParquetFile(source if source is not None else str(path))
    except (pa.ArrowException, OSError, ValueError) as e:
        raise StoreError(f"{path}: not a readable Parquet file ({str(e)[:200]})") from None
    md = pf.metadata
    if md.num_rows > max_rows:
        raise StoreError(f"{path}: its footer claims {md.num_rows} rows, more than "
                         f"{limit or f'the {max_rows} it may hold here'}")
    schema = pf.schema_arrow
    missing = [c for c in REQUIRED if c not in schema.names]
    if missing:
        raise StoreError(f"{path}: no column {', '.join(missing)} (an embeddings file needs source, key, embedding; "
                         f"it has {schema.names[:8]})")
    for c in ("source", "key"):
        if not _string_type(schema.field(c).type):
            raise StoreError(f"{path}: column {c!r} is {schema.field(c).type}, not strings")
    et = schema.field("embedding").type
    if not (pa.types.is_list(et) or pa.types.is_large_list(et) or pa.types.is_fixed_size_list(et)) \
            or et.value_type not in _FLOATS:
        raise StoreError(f"{path}: column 'embedding' is {et}, not a list of float16, float32 or float64")
    dim = int(et.list_size) if pa.types.is_fixed_size_list(et) else None
    if dim is not None and not 1 <= dim <= MAX_DIM:
        raise StoreError(f"{path}: embeddings of {dim} values; at most {MAX_DIM} are read")
    leaf = schema.names.index("embedding")
    for g in range(md.num_row_groups):
        rg = md.row_group(g)
        if rg.total_byte_size > MAX_ROW_GROUP_BYTES:
            raise StoreError(f"{path}: row group {g} holds {rg.total_byte_size} bytes, more than the "
                             f"{MAX_ROW_GROUP_BYTES} read at once; rewrite it with smaller row groups")
        values = next((rg.column(c).num_values for c in range(rg.num_columns)
                       if rg.column(c).path_in_schema.split(".")[0] == schema.names[leaf]), 0)
        if values > max(rg.num_rows, 1) * MAX_DIM:
            raise StoreError(f"{path}: row group {g} holds {values} embedding values for {rg.num_rows} rows, more "
                             f"than {MAX_DIM} a row")
    return EmbeddingFile(path, pf, int(md.num_rows), dim, et.value_type)


@dataclass
class Batch:
    sources: pa.Array  # strings
    keys: pa.Array  # strings, no nulls
    vectors: np.ndarray  # (B, D), the file's float type; zeros where ``present`` is False
    present: np.ndarray  # bool (B,): the row has an embedding (a null list has not)


def iter_batches(ef: EmbeddingFile, *, dim: int | None, batch_rows: int = 65536) -> Iterator[Batch]:
    """Checked batches of ``ef``; ``dim``: the dimension the caller expects (None: whatever the first row has)."""
    want = dim if dim is not None else ef.dim
    if dim is not None and ef.dim is not None and ef.dim != dim:
        raise StoreError(f"{ef.path}: embeddings of {ef.dim} values where the others have {dim}")
    np_type = _FLOATS[ef.value_type]
    for rb in _record_batches(ef.file, batch_rows):
        sources = _strings(rb.column(0), ef.path, "source")
        keys = _strings(rb.column(1), ef.path, "key")
        emb = rb.column(2)
        present = np.asarray(emb.is_valid().to_numpy(zero_copy_only=False), bool)
        n = len(emb)
        if not pa.types.is_fixed_size_list(emb.type):
            lengths = np.asarray(pc.fill_null(pc.list_value_length(emb), 0).to_numpy(zero_copy_only=False), np.int64)
            if want is None and present.any():
                want = int(lengths[present][0])
                if not 1 <= want <= MAX_DIM:
                    raise StoreError(f"{ef.path}: embeddings of {want} values; 1 to {MAX_DIM} are read")
            bad = np.flatnonzero(present & (lengths != (want or 0)))
            if bad.size:
                i = int(bad[0])
                raise StoreError(f"{ef.path}: mixed dimensions: key {keys[i].as_py()!r} has {int(lengths[i])} values "
                                 f"where the others have {want}")
        out = np.zeros((n, want or 0), np_type)
        if present.any():
            flat = emb.flatten().to_numpy(zero_copy_only=False)  # null elements become NaN
            out[present] = flat.reshape(int(present.sum()), want)
        yield Batch(sources, keys, out, present)


def _record_batches(pf: pq.ParquetFile, batch_rows: int) -> Iterator[pa.RecordBatch]:
    """The file's rows in batches, one row group at a time: pyarrow's reader over a whole file holds on to the
    row groups it has read (peak ≈ the file), over one row group to that row group and a batch."""
    for g in range(pf.metadata.num_row_groups):
        yield from pf.iter_batches(batch_size=batch_rows, row_groups=[g], columns=list(REQUIRED))


def _strings(col: pa.Array, path: Path, name: str) -> pa.Array:
    if pa.types.is_dictionary(col.type):
        col = col.dictionary_decode()
    if col.null_count:
        i = int(np.flatnonzero(~np.asarray(col.is_valid().to_numpy(zero_copy_only=False), bool))[0])
        raise StoreError(f"{path}: row {i} has a null {name}")
    return col.cast(pa.string())


__all__ = ["Batch", "EmbeddingFile", "iter_batches", "open_embeddings"]
