"""Per-source random-access index: for every sample, its shard file, byte offset, byte size and key digest.

Built from each set's manifest.json and index.parquet (columns ``key``, ``shard``, ``offset``, ``size``) and put
in the canonical order (shards in manifest order, samples by offset), which defines a source's sample ids
``0..N-1``. The index is not trusted: a row naming an unknown shard, a null or an impossible offset or size gets
file ``-1``, and the reader compares the key it finds at a row's offset with the row's key digest, so a row
pointing elsewhere is counted (``index_mismatch``) instead of silently streaming another sample.

24 bytes per sample (int32 file, int64 offset, int32 size, uint64 key digest). So that many DataLoader workers
and ranks on one node share one copy, the arrays are cached as ``.npy`` files and memory-mapped; the cache is
keyed by a digest of the sets' shard hashes and by each index file's size and mtime, so an edited index is
rebuilt (:mod:`.index_cache`, which also keeps the cache within its byte budget). Pickling a cached index
(spawn workers) sends only the cache path.
"""
from __future__ import annotations

import hashlib
import logging
import operator
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..format.limits import max_sample_bytes
from ..format.manifest import INDEX_NAME, ManifestError, iter_index, load_manifest, read_index
from ..format.selection import Selection, open_selection
from . import index_cache
from .plan import mix64, mix64_int
from .. import storage

log = logging.getLogger("defm_data.stream")

CACHE_VERSION = 2


_P = 0x100000001B3  # the 64-bit FNV prime: odd, so the polynomial below is a bijection per length
_MASK = (1 << 64) - 1
_Q = pow(_P, -1, 1 << 64)  # P's inverse mod 2^64
_DIGEST_CHUNK_BYTES = 1 << 22  # key bytes hashed per vectorised step (bounded memory for any index)
#: longer keys are not indexed (their rows are unusable): sanitised keys are ~100 bytes
MAX_KEY_BYTES = 4096


#: P^k mod 2^64 for every key length the index holds (the polynomial of one key as one sum in C)
_P_POWERS = [pow(_P, k, 1 << 64) for k in range(MAX_KEY_BYTES)]


def key_digest(key: str) -> int:
    """64-bit digest of a sample key, stored per index row and compared with the key found in the shard.

    ``mix64(Σ b_i·P^(n−1−i) mod 2^64 ⊕ n)`` over the key's UTF-8 bytes: a polynomial, so :func:`key_digests`
    computes the same value for millions of index rows at once with numpy. One key (the stream checks one per
    sample it reads) is summed with Python integers, about 1 µs.
    """
    raw = key.encode("utf-8", "surrogateescape")
    n = len(raw)
    if n <= MAX_KEY_BYTES:
        h = sum(map(operator.mul, raw, _P_POWERS[n - 1::-1] if n else ())) & _MASK
    else:
        h = 0
        for b in raw:
            h = (h * _P + b) & _MASK
    return mix64_int(h ^ n)


def _key_digests(keys: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`key_digest` of every key, usable mask), vectorised; a null, a key over ``MAX_KEY_BYTES`` or a
    non-string column is unusable (digest 0)."""
    out = np.zeros(len(keys), np.uint64)
    usable = np.zeros(len(keys), bool)
    try:
        keys = keys.cast(pa.large_string())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return out, usable
    pos = 0
    need = min(max((c.buffers()[2].size if c.buffers()[2] is not None else 0) for c in keys.chunks) if keys.chunks
               else 0, _DIGEST_CHUNK_BYTES) + MAX_KEY_BYTES + 1  # the longest span one step hashes
    tables = _powers(_Q, need), _powers(_P, need)
    for chunk in keys.chunks:
        offsets = np.frombuffer(chunk.buffers()[1], np.int64)[chunk.offset:chunk.offset + len(chunk) + 1]
        data = np.frombuffer(chunk.buffers()[2], np.uint8) if chunk.buffers()[2] is not None else np.zeros(0, np.uint8)
        ok = np.asarray(chunk.is_valid().to_numpy(zero_copy_only=False), bool) & (np.diff(offsets) <= MAX_KEY_BYTES)
        lo = 0
        while lo < len(chunk):  # rows [lo, hi) hold at most _DIGEST_CHUNK_BYTES bytes
            hi = min(max(lo + 1, int(np.searchsorted(offsets, offsets[lo] + _DIGEST_CHUNK_BYTES, "right")) - 1),
                     len(chunk))
            rows = np.flatnonzero(ok[lo:hi]) + lo
            if len(rows):
                out[pos + rows] = _digest_rows(data, offsets[rows], offsets[rows + 1], *tables)
            lo = hi
        usable[pos:pos + len(chunk)] = ok
        pos += len(chunk)
    return out, usable


def key_digests(keys: pa.Array | pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """(:func:`key_digest` of every key of a string column, usable mask), vectorised and in bounded memory (a
    null, a key over ``MAX_KEY_BYTES`` or a column that is not strings is unusable, digest 0): the public name, for
    readers that pick or match index rows by key (the report's seeded choice, the embeddings' alignment)."""
    return _key_digests(pa.chunked_array([keys]) if isinstance(keys, pa.Array) else keys)


def _digest_rows(data: np.ndarray, starts: np.ndarray, ends: np.ndarray, q_pow: np.ndarray,
                 p_pow: np.ndarray) -> np.ndarray:
    """The digests of the keys ``data[starts[j]:ends[j]]`` (each at most ``MAX_KEY_BYTES``, all in one chunk);
    ``q_pow``, ``p_pow``: the powers of ``Q`` and ``P`` up to the chunk's length.

    With ``Q = P⁻¹ mod 2^64`` and prefix sums ``S[i] = Σ_{j<i} b_j·Q^j``, a key's polynomial is
    ``P^(e−1)·(S[e] − S[s])``: three contiguous passes over the bytes instead of one gather per byte.
    """
    lengths = (ends - starts).astype(np.uint64)
    lo = int(starts.min())
    s_rel, e_rel = starts - lo, ends - lo
    n = int(e_rel.max())
    prefix = np.zeros(n + 1, np.uint64)
    np.cumsum(data[lo:lo + n].astype(np.uint64) * q_pow[:n], out=prefix[1:])
    h = p_pow[np.maximum(e_rel - 1, 0)] * (prefix[e_rel] - prefix[s_rel])  # empty keys: 0
    return mix64(h ^ lengths)


def _powers(base: int, n: int) -> np.ndarray:
    """``base^0 .. base^(n−1)`` mod 2^64, by doubling: ``p[m:2m] = p[:m]·base^m``."""
    p = np.empty(max(n, 1), np.uint64)
    p[0], m = 1, 1
    while m < n:
        k = min(m, n - m)
        np.multiply(p[:k], np.uint64(pow(base, m, 1 << 64)), out=p[m:m + k])
        m += k
    return p


def _int_column(t: pa.Table, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(values as int64, valid mask); nulls and non-integer columns give invalid rows instead of an error."""
    col = t.column(name)
    try:
        col = col.cast(pa.int64())
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        return np.zeros(len(col), np.int64), np.zeros(len(col), bool)
    valid = np.asarray(pc.is_valid(col).to_numpy(zero_copy_only=False), bool)
    return np.asarray(pc.fill_null(col, 0).to_numpy(zero_copy_only=False), np.int64), valid


def _shard_counts(files: np.ndarray, shards: int) -> np.ndarray:
    """Samples per shard of a filtered index in canonical order (its unusable rows, file -1, sort first and are
    counted with the first shard)."""
    counts = np.bincount(files[files >= 0], minlength=shards).astype(np.int64)
    if shards:
        counts[0] += int((files < 0).sum())
    return counts


class StreamIndexError(ManifestError):
    """A set whose index does not agree with its manifest."""


def _set_rows(d: Path | str, m: dict[str, Any], base: int,
              sel: Selection | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(file, offset, size, key digest) of every index row of one set (that ``sel`` keeps), in index order, read a
    row group at a time (what a build holds beyond these 24 bytes a row is one group's columns; a selection's
    mask is a byte a row of the set); file ``-1``: an unusable row."""
    names = pa.array([s["path"] for s in m["shards"]], pa.string())
    shard_bytes = np.asarray([s["bytes"] for s in m["shards"]] + [0], np.int64)  # [-1]: no shard, 0 bytes
    max_size = min(max_sample_bytes(), np.iinfo(np.int32).max)
    ip = storage.join(d, m.get("index", INDEX_NAME))
    max_rows = sum(int(s["num_samples"]) for s in m["shards"])
    files, offsets, sizes, digests = [], [], [], []
    pos = 0
    try:
        kept = None if sel is None else sel.kept_mask(m, read_index(ip, ["key"], max_rows=max_rows).column("key"),
                                                      storage.display(str(d)))
        for t in iter_index(ip, ["key", "shard", "offset", "size"], max_rows=max_rows):
            if kept is not None:
                pos, t = pos + t.num_rows, t.filter(pa.array(kept[pos:pos + t.num_rows]))
            shard = pc.index_in(t.column("shard").cast(pa.string()), value_set=names)
            fidx = np.asarray(pc.fill_null(shard, -1).to_numpy(zero_copy_only=False), np.int64)
            off, off_ok = _int_column(t, "offset")
            size, size_ok = _int_column(t, "size")
            digest, key_ok = key_digests(t.column("key"))
            ok = (fidx >= 0) & off_ok & size_ok & key_ok & (off >= 0) & (off % 512 == 0) & (size >= 1024)
            ok &= (size <= max_size) & (off <= shard_bytes[fidx] - size)
            files.append(np.where(ok, fidx, -1).astype(np.int32))
            offsets.append(np.where(ok, off, 0))
            sizes.append(np.where(ok, size, 0).astype(np.int32))
            digests.append(digest)
    except (OSError, ValueError, KeyError, pa.ArrowException) as e:
        raise StreamIndexError(f"{ip}: cannot read the per-sample index ({e})") from e
    f = np.concatenate(files) if files else np.zeros(0, np.int32)
    bad = int((f < 0).sum())
    if bad:
        log.warning("%s: %d index rows are unusable (unknown shard, null key, or an offset/size outside the shard); "
                    "they will be counted as index_mismatch when drawn", ip, bad)
    got = np.bincount(f[f >= 0], minlength=len(names))
    for i, s in enumerate(m["shards"]):
        if sel is None and got[i] != int(s["num_samples"]):
            log.warning("%s: %d index rows for shard %s, manifest says %s", ip, got[i], s["path"], s["num_samples"])
    return (np.where(f >= 0, f + base, -1).astype(np.int32), np.concatenate(offsets) if offsets else np.zeros(0, np.int64),
            np.concatenate(sizes) if sizes else np.zeros(0, np.int32),
            np.concatenate(digests) if digests else np.zeros(0, np.uint64))


class SourceIndex:
    """The samples of one mixture source (one or several sets), addressable by id."""

    def __init__(self, set_dirs: Sequence[Path | str], *, cache_root: Path | None | bool = None,
                 selection: str | os.PathLike | None = None):
        self.set_dirs = [d if storage.is_remote(d) else Path(d) for d in set_dirs]
        self.selection = None if selection is None else os.fspath(selection)
        self.shard_paths: list[str] = []
        self.remote_shards: dict[str, tuple[str, int]] = {}  # url → (sha256, bytes) as the manifests record them
        counts: list[int] = []
        h = hashlib.sha256(f"v{CACHE_VERSION}".encode())
        self._manifests = []
        for d in self.set_dirs:
            m = load_manifest(d)
            self._manifests.append(m)
            for s in m["shards"]:
                self.shard_paths.append(str(storage.join(d, s["path"])))
                if storage.is_remote(d):
                    self.remote_shards[self.shard_paths[-1]] = (str(s["sha256"]), int(s["bytes"]))
                counts.append(int(s["num_samples"]))
                h.update(f"{s['path']}:{s['sha256']}:{s['num_samples']};".encode())
            h.update(b"|")
        if self.selection is not None:  # fail now, before any index is read, when it was made for other sets
            sel = open_selection(self.selection)
            for d, m in zip(self.set_dirs, self._manifests):
                sel.find_set(m, storage.display(str(d)))
            h.update(f"selection:{sel.digest}|".encode())
        self.digest = h.hexdigest()[:32]
        for d, m in zip(self.set_dirs, self._manifests):  # the cache also follows edits of the index files
            h.update(f"{m.get('index_sha256', '')}|".encode())  # what the index's bytes are, where recorded
            ip = storage.join(d, m.get("index", INDEX_NAME))
            try:
                if storage.is_remote(ip):
                    from ..storage import fs as rfs

                    h.update(f"{rfs.info(str(ip)).get('etag')}|".encode())
                else:
                    st = os.stat(ip)
                    h.update(f"{st.st_size}:{st.st_mtime_ns}|".encode())
            except (OSError, storage.StorageError):
                h.update(b"-|")
        self._cache_key = h.hexdigest()[:32]
        self.shard_counts = np.asarray(counts, dtype=np.int64)
        self.n = int(self.shard_counts.sum())
        self._arrays: dict[str, np.ndarray] | None = None
        self._cache_dir: Path | None = None
        if cache_root is not False:
            root = index_cache.default_root() if cache_root in (None, True) else Path(cache_root)  # type: ignore[arg-type]
            self._cache_dir = root / self._cache_key
        if self.selection is not None:  # the source is the kept samples: its size comes from the filtered index
            self.n = len(self.arrays()["file"])
            self.shard_counts = _shard_counts(self.arrays()["file"], len(self.shard_paths))

    # ------------------------------------------------------------------------------------------ loading
    def _build(self) -> dict[str, np.ndarray]:
        files, offsets, sizes, digests = [], [], [], []
        base = 0
        sel = None if self.selection is None else open_selection(self.selection)
        expected = 0
        for d, m in zip(self.set_dirs, self._manifests):
            f, o, z, k = _set_rows(d, m, base, sel)
            files.append(f)
            offsets.append(o)
            sizes.append(z)
            digests.append(k)
            expected += len(f) if sel is not None else sum(int(s["num_samples"]) for s in m["shards"])
            base += len(m["shards"])
        f = np.concatenate(files) if files else np.zeros(0, np.int32)
        if len(f) != expected:
            raise StreamIndexError(f"{', '.join(str(d) for d in self.set_dirs)}: the index has {len(f)} rows, "
                                   f"the manifest{'s' if len(self.set_dirs) > 1 else ''} {expected} samples")
        o = np.concatenate(offsets) if offsets else np.zeros(0, np.int64)
        z = np.concatenate(sizes) if sizes else np.zeros(0, np.int32)
        k = np.concatenate(digests) if digests else np.zeros(0, np.uint64)
        if len(f) > 1 and not np.all((f[1:] > f[:-1]) | ((f[1:] == f[:-1]) & (o[1:] >= o[:-1]))):
            order = np.lexsort((o, f))  # an index not in shard and offset order (sets of this tool are)
            f, o, z, k = f[order], o[order], z[order], k[order]
        return {"file": f, "offset": o, "size": z, "keyhash": k}

    def _load_cached(self) -> dict[str, np.ndarray] | None:
        n = None if self.selection is not None else self.n
        return None if self._cache_dir is None else index_cache.load(self._cache_dir, n)

    def prepare(self) -> None:
        """Make sure the index exists: built and cached now when the cache lacks it, else left unmapped until it
        is first read (a mixture of thousands of sources opens without mapping each one's arrays)."""
        n = None if self.selection is not None else self.n
        if self._arrays is None and not (self._cache_dir is not None and index_cache.is_complete(self._cache_dir, n)):
            self.arrays()

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays, memory-mapped from the node's cache when it has them. The first process of a node to
        need them builds them under the cache's lock; every other rank and worker waits for it and maps its
        files, so a source is built once per node."""
        if self._arrays is None:
            arrs = self._load_cached()
            if arrs is None and self._cache_dir is not None:
                with index_cache.building(self._cache_dir) as writable:
                    arrs = self._load_cached()  # built by another process while this one waited
                    if arrs is None:
                        arrs = self._build()
                        if writable and index_cache.write(self._cache_dir, arrs, len(arrs["file"])):
                            arrs = self._load_cached() or arrs
                        else:
                            self._cache_dir = None
            elif arrs is None:
                arrs = self._build()
            self._arrays = arrs
        return self._arrays

    def locate(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(file, offset, size, key digest)`` of sample ids; file ``-1`` marks an unusable index row."""
        a = self.arrays()
        return a["file"][ids], a["offset"][ids], a["size"][ids], a["keyhash"][ids]

    # ------------------------------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, Any]:
        st = dict(self.__dict__)
        st["_manifests"] = [{"shards": m["shards"], "index": m.get("index", INDEX_NAME)} for m in self._manifests]
        if self._cache_dir is not None and self._arrays is not None:
            st["_arrays"] = None  # the receiver memory-maps the cache
        return st
