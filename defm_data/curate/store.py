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
(key digest and row number sorted per source; status, source, valid fraction, shard memory-mapped);
``benchmarks/bench_embed.py`` measures it. The pieces: :mod:`.mixture_rows` (the rows and the entry's files),
:mod:`.fill` (embeddings onto rows), :mod:`.align` (keys to rows), :mod:`.parquet_input` (reading Parquet safely).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa

from .. import storage
from ..format.manifest import load_manifest
from ..storage.locks import file_lock
from ..stream.mixture import MixtureConfig, SourceConfig, load_mixture
from .embeddings import EMBEDDING_STATUS, MixtureEmbeddings
from .fill import Filler, fill_from_import, fill_from_store, import_shape, open_import
from .mixture_rows import VectorFile, index_file, mark_unusable, read_index_rows
from .store_manifest import (MANIFEST_NAME, PLAN_NAME, StoreError, describe_inputs, read_manifest, set_contents,
                             sha256_json)

CACHE_VERSION = 1
UNKNOWN_KEYS = ("error", "count")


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

def _build(tmp: Path, mixture: MixtureConfig, described: Mapping[str, Any], emb: Path,
           manifest: Mapping[str, Any] | None, files: list[Path], unknown_keys: str, origin: dict[str, Any], key: str,
           progress: bool) -> None:
    index_files = []
    n = 0
    for src in mixture.sources:
        sets = []
        for loc in src.paths:
            m = load_manifest(loc)
            where, pf = index_file(loc, m)
            sets.append((where, pf, [s["path"] for s in m["shards"]]))
            n += pf.metadata.num_rows
        index_files.append(sets)
    rows = read_index_rows(tmp, index_files, n)
    if manifest is not None:
        dim, dtype = int(manifest["dim"]), manifest["dtype"]
        first = None
    else:
        first = open_import(files[0], n, unknown_keys)
        dim, dtype = import_shape(first)
    out = VectorFile(tmp / "vectors.npy", n, dim, dtype)
    filler = Filler(rows, out, unknown_keys, [s.name for s in mixture.sources])
    info: dict[str, Any] = {"origin": origin["kind"], "path": str(emb)}
    if manifest is not None:
        fill_from_store(rows, filler, emb, manifest, described, progress)
        info["store_skipped"] = manifest.get("skipped", {})
        digest = manifest["digest"]
    else:
        digest = fill_from_import(rows, filler, files, first, dim, n, unknown_keys, progress, mixture)
    out.close()
    vectors = np.load(tmp / "vectors.npy", mmap_mode="r+")
    mark_unusable(vectors, rows.status)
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


__all__ = ["UNKNOWN_KEYS", "default_cache_dir", "load_mixture_embeddings", "resolve_inputs"]
