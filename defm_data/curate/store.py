"""``load_mixture_embeddings(inputs, embeddings)``: one row per sample of a mixture, with its embedding, from an
embedding store (``defm-data embed``) or embeddings computed elsewhere (Parquet with ``source``, ``key``,
``embedding``).

**Rows** are the mixture's samples in its order (:mod:`defm_data.curate.embeddings`): source by source, set by set,
and within a set the rows of its ``index.parquet``. Each embedding is put on its row by ``(source, key)``
(:class:`~defm_data.curate.align.KeyTable`: sorted 64-bit key digests, every hit confirmed on the key itself), so
nothing depends on the order embeddings come in and nothing can land on the wrong row:

* a store must be complete and hold every set of the mixture by contents (the same shards, by sha256, as when it
  was made; a set that moved is fine, one that changed is refused, and a store may hold more sets than asked for).
  Each part is checked against the manifest (bytes, sha256, rows, dimension) before its rows are used, and must
  hold only keys of its own shard;
* an import is a Parquet file or a folder of them (``*.parquet``, sorted by name); ``source`` is the mixture's
  source name. Dimensions must agree across every file; ``(source, key)`` may appear once.

What a row can be: ``ok``, ``no_embedding`` (the store skipped an unreadable sample, or an import has no row or a
null embedding for it), ``nonfinite_embedding`` (NaN or inf) and ``zero_embedding`` (all zeros); the last three
are counted (``info["status"]``) and their vectors are zeros. An embedding whose key is not in the mixture is an
error naming the file and examples, or with ``unknown_keys="count"`` a count (``info["unknown_keys"]``). A key
twice, a column of the wrong type, mixed dimensions, a file that is too large for what it claims: an error naming
the file.

**Memory** is bounded by a chunk of rows, not by the mixture: the result is memory-mapped from a cache entry built
once — ``vectors.npy`` (N, D), ``keys.arrow`` (an Arrow IPC file of the keys), ``source_id.npy``, ``status.npy``,
``valid_fraction.npy`` — under ``cache_dir`` (default ``$DEFM_DATA_CACHE/embeddings``, else
``~/.cache/defm-data/embeddings``) in a folder named by the digest of (the store's digest or the imported files'
size and time, the sets' contents and index files, the options). It is built in a temporary folder and renamed;
processes that need the same entry build it once (a lock), and a second call maps it in milliseconds. While it is
built, an import is read one Parquet row group at a time (pyarrow decodes a row group at once, about four times its
size), the vectors go to their file with ``pwrite`` (never held in memory), and per sample about 40 bytes are kept
(key digest and row number sorted per source; status, source, valid fraction, shard memory-mapped); ``benchmarks/bench_embed.py``
measures it.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import mmap
import os
import shutil
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import storage
from ..format.manifest import INDEX_NAME, load_manifest
from ..format.shards import sha256_file
from ..storage.locks import file_lock
from ..stream.index import key_digests
from ..stream.mixture import MixtureConfig, SourceConfig, load_mixture
from .align import KeyTable
from .embeddings import EMBEDDING_STATUS, MixtureEmbeddings
from .parquet_input import MAX_ROW_GROUP_BYTES, iter_batches, open_embeddings
from .store_manifest import (MANIFEST_NAME, PLAN_NAME, StoreError, describe_inputs, read_manifest, set_contents,
                             sha256_json)

CACHE_VERSION = 1
UNKNOWN_KEYS = ("error", "count")
#: index rows read (and written into the cache) at once
CHUNK_ROWS = 65536
#: with unknown_keys="count", an import may hold this many times the mixture's samples (plus a margin)
IMPORT_ROWS_FACTOR = 16
_OK, _NONE, _NONFINITE, _ZERO = 0, 1, 2, 3
#: read vectors are dropped from memory this often
RELEASE_BYTES = 1 << 26
_EXAMPLES = 5


# ---------------------------------------------------------------------------------------------------------
# inputs

def resolve_inputs(inputs: Any, *, base_dir: str | os.PathLike | None = None) -> MixtureConfig:
    """A mixture from a set (path or URL), a list of sets (one source per distinct manifest ``source`` name, its
    sets in the order given), or a mixture YAML / dict / :class:`MixtureConfig`."""
    if isinstance(inputs, (list, tuple)):
        if not inputs:
            raise StoreError("no input sets")
        names: dict[str, list[Any]] = {}
        for item in inputs:
            one = load_mixture(item, base_dir=base_dir)
            for src in one.sources:
                names.setdefault(src.name, []).extend(src.paths)
        return MixtureConfig(tuple(SourceConfig(n, tuple(p), weight=1.0) for n, p in names.items()), 0, None,
                             " + ".join(storage.display(str(i)) for i in inputs))
    return load_mixture(inputs, base_dir=base_dir)


def default_cache_dir() -> Path:
    """``$DEFM_DATA_CACHE/embeddings``, else ``$XDG_CACHE_HOME/defm-data/embeddings`` (``~/.cache/...``)."""
    if os.environ.get("DEFM_DATA_CACHE"):
        return Path(os.environ["DEFM_DATA_CACHE"]) / "embeddings"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "defm-data" / "embeddings"


def _index_stamp(loc: Any, index: str) -> str:
    """What changes when a set's index file is edited: size and mtime, or a remote object's ETag."""
    ip = storage.join(loc, index)
    try:
        if storage.is_remote(ip):
            from ..storage import fs as rfs

            return str(rfs.info(str(ip)).get("etag"))
        st = os.stat(ip)
        return f"{st.st_size}:{st.st_mtime_ns}"
    except (OSError, storage.StorageError):
        return "-"


def _import_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".parquet" and not p.name.startswith("."))
        if not files:
            raise StoreError(f"{path}: neither an embedding store ({MANIFEST_NAME}) nor a folder of .parquet files")
        return files
    raise StoreError(f"{path}: no such file or folder")


# ---------------------------------------------------------------------------------------------------------
# the public call

def load_mixture_embeddings(inputs: Any, embeddings: str | os.PathLike, *, unknown_keys: str = "error",
                            cache_dir: str | os.PathLike | None = None, base_dir: str | os.PathLike | None = None,
                            progress: bool = False) -> MixtureEmbeddings:
    """The :class:`MixtureEmbeddings` of ``inputs`` from ``embeddings`` (see the module docstring).

    ``inputs``: a set path or URL, a list of them, or a mixture YAML / dict / :class:`MixtureConfig`.
    ``embeddings``: an embedding store folder, or a Parquet file or folder of Parquet files (local).
    ``unknown_keys``: ``error`` (default) or ``count`` for embeddings whose key is not in the mixture.
    """
    if unknown_keys not in UNKNOWN_KEYS:
        raise StoreError(f"unknown_keys must be one of {UNKNOWN_KEYS}, got {unknown_keys!r}")
    mixture = resolve_inputs(inputs, base_dir=base_dir)
    described = describe_inputs(mixture)
    emb = Path(embeddings)
    is_store = emb.is_dir() and ((emb / MANIFEST_NAME).exists() or (emb / PLAN_NAME).exists())
    if is_store:
        manifest = read_manifest(emb)
        origin: dict[str, Any] = {"kind": "store", "path": str(emb), "digest": manifest["digest"]}
        files: list[Path] = []
    else:
        manifest = None
        files = _import_files(emb)
        origin = {"kind": "import", "path": str(emb),
                  "files": [[str(f.resolve()), f.stat().st_size, f.stat().st_mtime_ns] for f in files]}
    stamps = [[_index_stamp(loc, st["index"]) for loc, st in zip(src.paths, d["sets"])]
              for src, d in zip(mixture.sources, described["sources"])]
    key = sha256_json({"version": CACHE_VERSION, "origin": origin, "unknown_keys": unknown_keys,
                       "inputs": [[s["name"], [set_contents(st) for st in s["sets"]]] for s in described["sources"]],
                       "index": stamps})[:32]
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    entry = root / key
    found = _open_entry(entry, key)
    if found is not None:
        return found
    root.mkdir(parents=True, exist_ok=True)
    with file_lock(root / f".{key}.lock"):
        found = _open_entry(entry, key)  # built by another process while this one waited
        if found is not None:
            return found
        tmp = root / f".{key}.{os.getpid()}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            _build(tmp, mixture, described, emb, manifest, files, unknown_keys, origin, key, progress)
            if entry.exists():  # a damaged entry: moved aside (a reader may still map its files), then removed
                trash = root / f".{key}.{os.getpid()}.old"
                os.replace(entry, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.replace(tmp, entry)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    found = _open_entry(entry, key)
    assert found is not None
    return found


def _open_entry(entry: Path, key: str) -> MixtureEmbeddings | None:
    try:
        meta = json.loads((entry / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    if meta.get("key") != key or meta.get("version") != CACHE_VERSION:
        return None
    try:
        def arr(name: str) -> np.ndarray:
            return np.load(entry / name, mmap_mode="r", allow_pickle=False)

        keys = pa.ipc.open_file(pa.memory_map(str(entry / "keys.arrow"))).read_all().column("key")
        out = MixtureEmbeddings(sources=tuple(meta["sources"]), source_id=arr("source_id.npy"), keys=keys,
                                vectors=arr("vectors.npy"), status=arr("status.npy"),
                                valid_fraction=arr("valid_fraction.npy"), digest=meta["digest"], info=meta["info"])
    except (OSError, ValueError, KeyError, pa.ArrowException):
        return None  # a damaged entry is rebuilt, never trusted
    return out if out.n == meta.get("n") else None


# ---------------------------------------------------------------------------------------------------------
# building an entry

class _Rows:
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
        self.status = mm("status.npy", np.uint8, _NONE)
        self.digest = mm(".digest.npy", np.uint64)
        self.usable = mm(".usable.npy", np.bool_)
        self.shard = mm(".shard.npy", np.int32)
        self.keys: pa.ChunkedArray | None = None
        self.sets: list[tuple[int, int, int, int]] = []  # (source, set, first row, end row)

    def keys_at(self, rows: np.ndarray) -> pa.Array:
        assert self.keys is not None
        got = self.keys.take(pa.array(np.asarray(rows, np.int64)))
        return pa.concat_arrays(got.chunks) if isinstance(got, pa.ChunkedArray) else got


def _index_file(loc: Any, m: Mapping[str, Any]) -> tuple[str, pq.ParquetFile]:
    ip = storage.join(loc, m.get("index", INDEX_NAME))
    where = storage.display(ip)
    try:
        local = storage.local_copy(ip)
        if not local.is_file():
            raise StoreError(f"{where}: not a regular file")
        pf = pq.ParquetFile(local)
    except (OSError, storage.StorageError, pa.ArrowException) as e:
        raise StoreError(f"{where}: cannot read the set's index ({str(e)[:200]})") from None
    md = pf.metadata
    if md.num_rows > int(m["num_samples"]):
        raise StoreError(f"{where}: {md.num_rows} rows, more than the {m['num_samples']} samples of its set")
    for g in range(md.num_row_groups):
        if md.row_group(g).total_byte_size > MAX_ROW_GROUP_BYTES:
            raise StoreError(f"{where}: row group {g} is {md.row_group(g).total_byte_size} bytes; too large to read")
    if "key" not in pf.schema_arrow.names or "shard" not in pf.schema_arrow.names:
        raise StoreError(f"{where}: no key or shard column (not a set's index)")
    return where, pf


def _read_index(tmp: Path, index_files: list[list[tuple[str, pq.ParquetFile, list[str]]]], n: int) -> _Rows:
    """Every set's index rows, in mixture order, into the per-row arrays and ``keys.arrow``."""
    rows = _Rows(tmp, n)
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


class _VectorFile:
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


class _Filler:
    """Puts embeddings on their rows: checks repeats, collects keys that have no row."""

    def __init__(self, rows: _Rows, vectors: _VectorFile, unknown_keys: str, names: Sequence[str]):
        self.rows, self.vectors, self.mode, self.names = rows, vectors, unknown_keys, list(names)
        self.unknown = 0
        self.unknown_examples: list[str] = []

    def put(self, found: np.ndarray, batch: Any, where: str, source: str | None = None) -> None:
        """Row ``found[i]`` (−1: none) gets the batch's vector ``i``; ``source``: the name to show for all rows."""
        missing = np.flatnonzero(found < 0)
        if missing.size:
            names = [f"{(batch.sources[int(i)].as_py() if source is None else source)}/{batch.keys[int(i)].as_py()}"
                     for i in missing[:_EXAMPLES]]
            if self.mode == "error":
                raise StoreError(f"{where}: {missing.size} embedding(s) whose (source, key) is not in the mixture, "
                                 f"e.g. {', '.join(repr(x) for x in names)}; embed the mixture again, or pass "
                                 "unknown_keys='count' (curate: --unknown-keys count) to leave them out")
            self.unknown += int(missing.size)
            self.unknown_examples.extend(names[:_EXAMPLES - len(self.unknown_examples)])
        hit = np.flatnonzero((found >= 0) & batch.present)
        target = found[hit]
        again = target[self.rows.status[target] != _NONE] if target.size else target
        if again.size or len(np.unique(target)) != len(target):
            row = int(again[0]) if again.size else int(target[np.flatnonzero(np.diff(np.sort(target)) == 0)[0]])
            raise StoreError(f"{where}: the key {self.rows.keys_at(np.array([row]))[0].as_py()!r} of source "
                             f"{self.names[int(self.rows.source_id[row])]!r} has a second embedding; (source, key) "
                             "may appear once")
        if target.size:
            order = np.argsort(target)
            self.vectors.write_rows(target[order], batch.vectors[hit[order]])
            self.rows.status[target] = _OK


def _build(tmp: Path, mixture: MixtureConfig, described: Mapping[str, Any], emb: Path,
           manifest: Mapping[str, Any] | None, files: list[Path], unknown_keys: str, origin: dict[str, Any], key: str,
           progress: bool) -> None:
    index_files = []
    n = 0
    for src in mixture.sources:
        sets = []
        for loc in src.paths:
            m = load_manifest(loc)
            where, pf = _index_file(loc, m)
            sets.append((where, pf, [s["path"] for s in m["shards"]]))
            n += pf.metadata.num_rows
        index_files.append(sets)
    rows = _read_index(tmp, index_files, n)
    if manifest is not None:
        dim, dtype = int(manifest["dim"]), manifest["dtype"]
        first = None
    else:
        first = _open_import(files[0], n, unknown_keys)
        dim, dtype = _import_shape(first)
    out = _VectorFile(tmp / "vectors.npy", n, dim, dtype)
    filler = _Filler(rows, out, unknown_keys, [s.name for s in mixture.sources])
    info: dict[str, Any] = {"origin": origin["kind"], "path": str(emb)}
    if manifest is not None:
        _fill_from_store(rows, filler, emb, manifest, described, progress)
        info["store_skipped"] = manifest.get("skipped", {})
        digest = manifest["digest"]
    else:
        digest = _fill_from_import(rows, filler, files, first, dim, n, unknown_keys, progress, mixture)
    out.close()
    vectors = np.load(tmp / "vectors.npy", mmap_mode="r+")
    _mark_unusable(vectors, rows.status)
    vectors.flush()
    counts = np.bincount(np.asarray(rows.status), minlength=len(EMBEDDING_STATUS))
    info["status"] = {name: int(counts[code]) for code, name in EMBEDDING_STATUS.items()}
    info["unknown_keys"] = {"count": filler.unknown, "examples": filler.unknown_examples}
    for a in (rows.source_id, rows.valid_fraction, rows.status):
        a.flush()
    del vectors, rows
    for name in (".digest.npy", ".usable.npy", ".shard.npy"):
        (tmp / name).unlink()
    meta = {"version": CACHE_VERSION, "key": key, "n": n, "dim": dim, "dtype": dtype, "digest": digest,
            "sources": [s.name for s in mixture.sources], "info": info}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")


def _import_limit(n: int, unknown_keys: str) -> int:
    return n if unknown_keys == "error" else IMPORT_ROWS_FACTOR * n + 1_000_000


def _open_import(f: Path, n: int, unknown_keys: str) -> Any:
    limit = _import_limit(n, unknown_keys)
    why = (f"the mixture's {n} samples (so some keys are not in the mixture, or twice)" if unknown_keys == "error"
           else f"{limit} ({IMPORT_ROWS_FACTOR} times the mixture's {n} samples, plus 10^6)")
    return open_embeddings(f, max_rows=limit, limit=why)


def _import_shape(ef: Any) -> tuple[int, str]:
    dim = ef.dim
    if dim is None:
        for b in iter_batches(ef, dim=None, batch_rows=1024):
            if b.present.any():
                dim = b.vectors.shape[1]
                break
    if dim is None:
        raise StoreError(f"{ef.path}: no embedding in the file to take the dimension from")
    return int(dim), "float16" if ef.value_type == pa.float16() else "float32"


def release_pages(a: np.ndarray) -> None:
    """Write a memory map's dirty pages to its file and drop them from this process's resident set."""
    mm = getattr(a, "_mmap", None)
    if isinstance(a, np.memmap) and mm is not None:
        a.flush()
        with contextlib.suppress(OSError, ValueError, AttributeError):
            mm.madvise(mmap.MADV_DONTNEED)


def _mark_unusable(vectors: np.ndarray, status: np.ndarray) -> None:
    """NaN / inf rows become nonfinite, all-zero rows zero; both, and rows without an embedding, hold zeros."""
    step = max(CHUNK_ROWS, RELEASE_BYTES // max(1, vectors.shape[1] * vectors.itemsize) // 4)
    for a in range(0, len(status), CHUNK_ROWS):
        if a and a % step < CHUNK_ROWS:
            release_pages(vectors)
        b = min(a + CHUNK_ROWS, len(status))
        v, st = vectors[a:b], status[a:b]
        ok = st == _OK
        nonfinite = ok & ~np.isfinite(v).all(axis=1)
        zero = ok & ~nonfinite & ~(v != 0).any(axis=1)
        st[nonfinite], st[zero] = _NONFINITE, _ZERO
        if nonfinite.any():
            v[nonfinite] = 0


def _bar(total: int, unit: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc="align embeddings", disable=not progress, dynamic_ncols=True)


def _fill_from_store(rows: _Rows, filler: _Filler, store: Path, manifest: Mapping[str, Any],
                     described: Mapping[str, Any], progress: bool) -> None:
    held: dict[str, tuple[int, int]] = {}
    for si, src in enumerate(manifest["inputs"]["sources"]):
        for ti, st in enumerate(src["sets"]):
            held.setdefault(set_contents(st), (si, ti))
    parts = {(p["source"], p["set"], p["shard"]): p for p in manifest["parts"]}
    dim = int(manifest["dim"])
    with _bar(rows.n, "sample", progress) as bar:
        for si, ti, lo, hi in rows.sets:
            entry = described["sources"][si]["sets"][ti]
            name = described["sources"][si]["name"]
            where_set = held.get(set_contents(entry))
            if where_set is None:
                raise StoreError(f"{store}: does not hold the embeddings of set {entry['path']} (source {name!r}): "
                                 f"no set of the store has its shards ({len(entry['shards'])} shards; the store was "
                                 f"made from {manifest['inputs'].get('origin')}). Embed it: defm-data embed ... "
                                 f"--out {store} (with --overwrite to replace the store)")
            codes = np.asarray(rows.shard[lo:hi])
            order = np.argsort(codes, kind="stable")
            bounds = np.searchsorted(codes[order], np.arange(len(entry["shards"]) + 1), side="left")
            for j, sh in enumerate(entry["shards"]):
                sel = lo + order[bounds[j]:bounds[j + 1]]
                part = parts[(where_set[0], where_set[1], sh["path"])]
                table = KeyTable(sel, rows.digest[sel], rows.usable[sel], rows.keys_at,
                                 where=f"{entry['path']}/{INDEX_NAME} (shard {sh['path']})")
                for batch, pf_where in _part_batches(store, part, dim):
                    filler.put(table.lookup(batch.keys), batch, pf_where, source=name)
                bar.update(len(sel))


def _part_batches(store: Path, part: Mapping[str, Any], dim: int) -> Iterator[tuple[Any, str]]:
    """A part's checked batches: its size and sha256 against the manifest, then its footer and rows."""
    path = store / part["file"]
    try:
        size = path.stat().st_size
    except OSError:
        raise StoreError(f"{path}: missing (the store lists it); rerun `defm-data embed` into {store}") from None
    if size != part["bytes"]:
        raise StoreError(f"{path}: {size} bytes, the store's manifest says {part['bytes']}")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != part["part_sha256"]:
        raise StoreError(f"{path}: its sha256 differs from the store's manifest (the file was changed)")
    ef = open_embeddings(path, max_rows=int(part["rows"]), source=pa.BufferReader(data))
    if ef.num_rows != part["rows"]:
        raise StoreError(f"{path}: {ef.num_rows} rows, the store's manifest says {part['rows']}")
    for b in iter_batches(ef, dim=dim):
        yield b, str(path)


def _fill_from_import(rows: _Rows, filler: _Filler, files: list[Path], first: Any, dim: int, n: int,
                      unknown_keys: str, progress: bool, mixture: MixtureConfig) -> str:
    names = [s.name for s in mixture.sources]
    bounds = [(0, 0)] * len(names)
    for si in range(len(names)):
        spans = [(lo, hi) for s, _, lo, hi in rows.sets if s == si]
        bounds[si] = (spans[0][0], spans[-1][1]) if spans else (0, 0)
    tables: dict[int, KeyTable] = {}
    name_set = pa.array(names, pa.string())
    digests = []
    limit = _import_limit(n, unknown_keys)
    total = 0
    with _bar(n, "row", progress) as bar:
        for f in files:
            ef = first if f == files[0] else _open_import(f, n, unknown_keys)
            total += ef.num_rows
            if total > limit:
                raise StoreError(f"{f}: the imported files hold {total} rows, more than the mixture's {n} samples: "
                                 "keys that are not in the mixture, or keys twice")
            for batch in iter_batches(ef, dim=dim):
                sid = np.asarray(pc.fill_null(pc.index_in(batch.sources, value_set=name_set), -1)
                                 .to_numpy(zero_copy_only=False), np.int64)
                found = np.full(len(sid), -1, np.int64)
                for s in np.unique(sid[sid >= 0]):
                    sel = np.flatnonzero(sid == s)
                    if s not in tables:
                        lo, hi = bounds[s]
                        tables[int(s)] = KeyTable(np.arange(lo, hi, dtype=np.int64), rows.digest[lo:hi],
                                                  rows.usable[lo:hi], rows.keys_at,
                                                  where=f"source {names[s]!r} of {mixture.origin}")
                    found[sel] = tables[int(s)].lookup(batch.keys.take(pa.array(sel)))
                filler.put(found, batch, str(f))
                bar.update(len(batch.keys))
            digests.append([f.name, sha256_file(f)])
    return sha256_json({"import": digests})


__all__ = ["UNKNOWN_KEYS", "default_cache_dir", "load_mixture_embeddings", "resolve_inputs"]
