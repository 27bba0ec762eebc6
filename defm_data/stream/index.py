"""Per-source random-access index: for every sample, its shard file, byte offset and byte size.

Built from each set's manifest.json and index.parquet (columns ``shard``, ``offset``, ``size``) and put in the
canonical order (shards in manifest order, samples by offset), which defines a source's sample ids ``0..N-1``.

16 bytes per sample (int32 file, int64 offset, int32 size). So that many DataLoader workers and ranks on one
node share one copy, the arrays are cached as ``.npy`` files (keyed by a digest of the sets' shard hashes) and
memory-mapped; pickling a cached index (spawn workers) sends only the cache path.
"""
from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow.parquet as pq

from ..format.manifest import INDEX_NAME, ManifestError, load_manifest
from .. import storage

log = logging.getLogger("defm_data.stream")

CACHE_VERSION = 1
_FIELDS = ("file", "offset", "size")


def default_cache_root() -> Path:
    env = os.environ.get("DEFM_STREAM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "stream-index"


class StreamIndexError(ManifestError):
    """A set whose index does not agree with its manifest."""


class SourceIndex:
    """The samples of one mixture source (one or several sets), addressable by id."""

    def __init__(self, set_dirs: Sequence[Path | str], *, cache_root: Path | None | bool = None):
        self.set_dirs = [d if storage.is_remote(d) else Path(d) for d in set_dirs]
        self.shard_paths: list[str] = []
        counts: list[int] = []
        h = hashlib.sha256(f"v{CACHE_VERSION}".encode())
        self._manifests = []
        for d in self.set_dirs:
            m = load_manifest(d)
            self._manifests.append(m)
            for s in m["shards"]:
                self.shard_paths.append(str(storage.join(d, s["path"])))
                counts.append(int(s["num_samples"]))
                h.update(f"{s['path']}:{s['sha256']}:{s['num_samples']};".encode())
            h.update(b"|")
        self.digest = h.hexdigest()[:32]
        self.shard_counts = np.asarray(counts, dtype=np.int64)
        self.n = int(self.shard_counts.sum())
        self._arrays: dict[str, np.ndarray] | None = None
        self._cache_dir: Path | None = None
        if cache_root is not False:
            root = default_cache_root() if cache_root in (None, True) else Path(cache_root)  # type: ignore[arg-type]
            self._cache_dir = root / self.digest

    # ------------------------------------------------------------------------------------------ loading
    def _build(self) -> dict[str, np.ndarray]:
        files, offsets, sizes = [], [], []
        base = 0
        for d, m in zip(self.set_dirs, self._manifests):
            names = {s["path"]: base + i for i, s in enumerate(m["shards"])}
            ip = storage.join(d, m.get("index", INDEX_NAME))
            try:
                t = pq.read_table(storage.local_copy(ip), columns=["shard", "offset", "size"])
            except (OSError, ValueError) as e:  # pyarrow raises ArrowInvalid (a ValueError) on bad files
                raise StreamIndexError(f"{ip}: cannot read the per-sample index ({e})") from e
            shard_col = t.column("shard").to_pylist()
            try:
                fidx = np.fromiter((names[s] for s in shard_col), dtype=np.int32, count=len(shard_col))
            except KeyError as e:
                raise StreamIndexError(f"{ip}: row names shard {e.args[0]!r}, which the manifest does not list") from e
            files.append(fidx)
            offsets.append(t.column("offset").to_numpy().astype(np.int64))
            sizes.append(t.column("size").to_numpy().astype(np.int32))
            got = np.bincount(fidx - base, minlength=len(m["shards"]))
            for i, s in enumerate(m["shards"]):
                if got[i] != int(s["num_samples"]):
                    raise StreamIndexError(f"{ip}: {got[i]} index rows for shard {s['path']}, manifest says {s['num_samples']}")
            base += len(m["shards"])
        f = np.concatenate(files) if files else np.zeros(0, np.int32)
        o = np.concatenate(offsets) if offsets else np.zeros(0, np.int64)
        z = np.concatenate(sizes) if sizes else np.zeros(0, np.int32)
        order = np.lexsort((o, f))
        return {"file": f[order], "offset": o[order], "size": z[order]}

    def _load_cached(self) -> dict[str, np.ndarray] | None:
        d = self._cache_dir
        if d is None or not (d / "complete").exists():
            return None
        try:
            arrs = {k: np.load(d / f"{k}.npy", mmap_mode="r") for k in _FIELDS}
        except (OSError, ValueError):
            return None
        return arrs if all(len(a) == self.n for a in arrs.values()) else None

    def _write_cache(self, arrs: dict[str, np.ndarray]) -> None:
        d = self._cache_dir
        assert d is not None
        try:
            d.mkdir(parents=True, exist_ok=True)
            for k in _FIELDS:
                tmp = d / f".{k}.{os.getpid()}.tmp.npy"
                np.save(tmp, arrs[k])
                os.replace(tmp, d / f"{k}.npy")
            (d / "complete").write_text(f"{self.n}\n")
        except OSError as e:  # a read-only home is not an error: keep the index in memory
            log.warning("stream index cache %s not writable (%s); keeping the index in memory", d, e)
            self._cache_dir = None

    def arrays(self) -> dict[str, np.ndarray]:
        if self._arrays is None:
            arrs = self._load_cached()
            if arrs is None:
                arrs = self._build()
                if self._cache_dir is not None:
                    self._write_cache(arrs)
                    arrs = self._load_cached() or arrs
            self._arrays = arrs
        return self._arrays

    def locate(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = self.arrays()
        return a["file"][ids], a["offset"][ids], a["size"][ids]

    # ------------------------------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        st = dict(self.__dict__)
        st["_manifests"] = [{"shards": m["shards"], "index": m.get("index", INDEX_NAME)} for m in self._manifests]
        if self._cache_dir is not None and self._arrays is not None:
            st["_arrays"] = None  # the receiver memory-maps the cache
        return st
