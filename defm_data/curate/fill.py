"""Putting embeddings on the mixture's rows (:mod:`defm_data.curate.store`): from a store's parts, shard by shard,
or from imported Parquet files, batch by batch; every key found by :class:`~defm_data.curate.align.KeyTable`, every
repeat, unknown key and bad file refused or counted (see the store module's docstring)."""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..format.manifest import INDEX_NAME
from ..format.shards import sha256_file
from ..stream.mixture import MixtureConfig
from .align import KeyTable
from .mixture_rows import STATUS_NONE, STATUS_OK, MixtureRows, VectorFile
from .parquet_input import iter_batches, open_embeddings
from .store_manifest import StoreError, set_contents, sha256_json

#: with unknown_keys="count", an import may hold this many times the mixture's samples (plus a margin)
IMPORT_ROWS_FACTOR = 16
_EXAMPLES = 5


class Filler:
    """Puts embeddings on their rows: checks repeats, collects keys that have no row."""

    def __init__(self, rows: MixtureRows, vectors: VectorFile, unknown_keys: str, names: Sequence[str]):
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
        again = target[self.rows.status[target] != STATUS_NONE] if target.size else target
        if again.size or len(np.unique(target)) != len(target):
            row = int(again[0]) if again.size else int(target[np.flatnonzero(np.diff(np.sort(target)) == 0)[0]])
            raise StoreError(f"{where}: the key {self.rows.keys_at(np.array([row]))[0].as_py()!r} of source "
                             f"{self.names[int(self.rows.source_id[row])]!r} has a second embedding; (source, key) "
                             "may appear once")
        if target.size:
            order = np.argsort(target)
            self.vectors.write_rows(target[order], batch.vectors[hit[order]])
            self.rows.status[target] = STATUS_OK


def import_limit(n: int, unknown_keys: str) -> int:
    return n if unknown_keys == "error" else IMPORT_ROWS_FACTOR * n + 1_000_000


def open_import(f: Path, n: int, unknown_keys: str) -> Any:
    limit = import_limit(n, unknown_keys)
    why = (f"the mixture's {n} samples (so some keys are not in the mixture, or twice)" if unknown_keys == "error"
           else f"{limit} ({IMPORT_ROWS_FACTOR} times the mixture's {n} samples, plus 10^6)")
    return open_embeddings(f, max_rows=limit, limit=why)


def import_shape(ef: Any) -> tuple[int, str]:
    dim = ef.dim
    if dim is None:
        for b in iter_batches(ef, dim=None, batch_rows=1024):
            if b.present.any():
                dim = b.vectors.shape[1]
                break
    if dim is None:
        raise StoreError(f"{ef.path}: no embedding in the file to take the dimension from")
    return int(dim), "float16" if ef.value_type == pa.float16() else "float32"


def _bar(total: int, unit: str, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc="align embeddings", disable=not progress, dynamic_ncols=True)


def fill_from_store(rows: MixtureRows, filler: Filler, store: Path, manifest: Mapping[str, Any],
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


def fill_from_import(rows: MixtureRows, filler: Filler, files: list[Path], first: Any, dim: int, n: int,
                      unknown_keys: str, progress: bool, mixture: MixtureConfig) -> str:
    names = [s.name for s in mixture.sources]
    bounds = [(0, 0)] * len(names)
    for si in range(len(names)):
        spans = [(lo, hi) for s, _, lo, hi in rows.sets if s == si]
        bounds[si] = (spans[0][0], spans[-1][1]) if spans else (0, 0)
    tables: dict[int, KeyTable] = {}
    name_set = pa.array(names, pa.string())
    digests = []
    limit = import_limit(n, unknown_keys)
    total = 0
    with _bar(n, "row", progress) as bar:
        for f in files:
            ef = first if f == files[0] else open_import(f, n, unknown_keys)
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


__all__ = ["Filler", "fill_from_import", "fill_from_store", "import_shape", "open_import"]
