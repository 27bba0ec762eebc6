"""Writing a selection folder (``selection.parquet``, ``selection.json``, pictures), all or nothing.

The folder is built beside its final place (``.<name>.defm-staging``) and moved in when complete. An existing
selection is replaced only with ``overwrite``, and only when it holds nothing but what ``curate`` wrote (its two
files and the pictures its JSON names); anything else in the folder refuses the run before any work.
Same inputs give the same bytes: the JSON holds no time and no machine-dependent value, and the Parquet is
written with fixed options.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import __version__, storage
from ..format.manifest import load_manifest
from ..format.selection import FORMAT_NAME, FORMAT_VERSION, JSON_NAME, PARQUET_NAME, cluster_column, schema, set_digest
from ..util import atomic_write_bytes
from .config import CurateError
from .embeddings import MixtureEmbeddings
from .pipeline import KEPT, REASONS, CurateResult

ROW_GROUP = 1 << 16
STAGING_SUFFIX = ".defm-staging"


def inputs_of(mixture: Any) -> list[dict[str, Any]]:
    """The ``inputs`` entry of a selection for a :class:`~defm_data.stream.mixture.MixtureConfig`: every source's
    sets with their shard digests and sample counts, in the mixture's order."""
    out = []
    for src in mixture.sources:
        sets = []
        for p in src.paths:
            m = load_manifest(p)
            sets.append({"path": storage.display(str(p)), "digest": set_digest(m),
                         "num_samples": int(m["num_samples"])})
        out.append({"source": src.name, "sets": sets})
    return out


def _check_inputs(emb: MixtureEmbeddings, inputs: Sequence[Mapping[str, Any]]) -> None:
    names = [s["source"] for s in inputs]
    if tuple(names) != tuple(emb.sources):
        raise CurateError(f"the embeddings' sources {list(emb.sources)} are not the inputs' {names}")
    counts = np.bincount(np.asarray(emb.source_id), minlength=len(names))
    for i, s in enumerate(inputs):
        n = sum(int(x["num_samples"]) for x in s["sets"])
        if n != counts[i]:
            raise CurateError(f"source {s['source']!r}: {counts[i]} embedding rows, its sets hold {n} samples")
    if emb.n and np.any(np.diff(np.asarray(emb.source_id)) < 0):
        raise CurateError("embedding rows must come source by source, in the mixture's order")


def selection_table(emb: MixtureEmbeddings, r: CurateResult, evaluation: MixtureEmbeddings | None) -> pa.Table:
    n = emb.n
    names = pa.array(list(emb.sources), pa.string())
    source = pc.take(names, pa.array(np.asarray(emb.source_id, np.int32)))
    keys = emb.keys if isinstance(emb.keys, pa.ChunkedArray) else pa.chunked_array([emb.keys])
    keys = keys.cast(pa.string()).combine_chunks()
    reason = pc.take(pa.array(list(REASONS), pa.string()), pa.array(r.reason.astype(np.int8)))
    keep = pa.array(r.reason == KEPT)
    # duplicate_of points into the mixture's rows, or (eval_leak) into the evaluation's
    is_leak = r.reason == REASONS.index("eval_leak")
    dup = r.duplicate_of
    has = dup >= 0
    all_keys, all_src = keys, source
    if evaluation is not None and evaluation.n:
        ek = evaluation.keys if isinstance(evaluation.keys, pa.ChunkedArray) else pa.chunked_array([evaluation.keys])
        all_keys = pa.concat_arrays([keys, ek.cast(pa.string()).combine_chunks()])
        all_src = pa.concat_arrays([source, pc.take(pa.array(list(evaluation.sources), pa.string()),
                                                    pa.array(np.asarray(evaluation.source_id, np.int32)))])
    idx = np.where(is_leak, dup + n, dup)
    take = pa.array(np.maximum(idx, 0), mask=~has)
    cols = {"source": source, "key": keys, "keep": keep, "reason": reason,
            "duplicate_of": pc.take(all_keys, take), "duplicate_of_source": pc.take(all_src, take),
            "similarity": pa.array(r.similarity, pa.float32(), mask=np.isnan(r.similarity))}
    for level, lab in enumerate(r.clusters, 1):
        cols[cluster_column(level)] = pa.array(lab.astype(np.int32), pa.int32(), mask=lab < 0)
    return pa.table(cols, schema=schema(len(r.clusters)))


def counts_of(emb: MixtureEmbeddings, r: CurateResult) -> dict[str, Any]:
    by_reason = {REASONS[c]: int(v) for c, v in enumerate(np.bincount(r.reason, minlength=len(REASONS)))
                 if c != KEPT and v}
    by_source = {}
    src = np.asarray(emb.source_id)
    for i, name in enumerate(emb.sources):
        rr = r.reason[src == i]
        counts = np.bincount(rr, minlength=len(REASONS))
        by_source[name] = {"total": int(len(rr)), "kept": int(counts[KEPT]),
                           "dropped": {REASONS[c]: int(v) for c, v in enumerate(counts) if c != KEPT and v}}
    return {"total": emb.n, "kept": int(r.keep.sum()), "by_reason": by_reason, "by_source": by_source}


def _ours(d: Path) -> set[str]:
    """The names in ``d`` that an earlier ``curate`` wrote there (its JSON says which pictures)."""
    names = {JSON_NAME, PARQUET_NAME}
    try:
        meta = json.loads((d / JSON_NAME).read_text())
        names |= {p for p in meta.get("pictures", []) if isinstance(p, str) and "/" not in p and p not in (".", "..")}
    except (OSError, ValueError, AttributeError):
        pass
    return names


def check_out(out: str | os.PathLike, overwrite: bool) -> Path:
    """Refuse, before any work, an ``--out`` that is not ours to write (see the module docstring)."""
    if storage.is_remote(out):
        raise CurateError(f"{storage.display(str(out))}: --out must be a local folder (the selection is small; "
                          "copy it where the training reads it)")
    d = Path(out)
    if d.is_symlink() or (d.exists() and not d.is_dir()):
        raise CurateError(f"{d}: --out must be a folder (a link or a file is refused)")
    if d.exists():
        entries = sorted(p.name for p in d.iterdir())
        if entries:
            if not (d / JSON_NAME).is_file():
                raise CurateError(f"{d}: not empty and not a selection ({len(entries)} entries, e.g. {entries[0]})")
            foreign = sorted(set(entries) - _ours(d))
            if foreign:
                raise CurateError(f"{d}: holds files curate did not write ({', '.join(foreign[:3])}); choose "
                                  "another --out")
            if not overwrite:
                raise CurateError(f"{d}: already holds a selection; pass --overwrite to replace it")
    return d


def write_selection(out: str | os.PathLike, emb: MixtureEmbeddings, r: CurateResult, *,
                    inputs: Sequence[Mapping[str, Any]], evaluation: MixtureEmbeddings | None = None,
                    against: Sequence[Mapping[str, Any]] = (), overwrite: bool = False,
                    pictures: Callable[[Path], list[str]] | None = None) -> dict[str, Any]:
    """Write the selection folder ``out``; ``pictures(staging_dir)`` draws into it and names its files."""
    d = check_out(out, overwrite)
    _check_inputs(emb, inputs)
    staging = d.with_name(f".{d.name}{STAGING_SUFFIX}")
    if staging.is_symlink() or (staging.exists() and not staging.is_dir()):
        raise CurateError(f"{staging}: in the way of the staging folder (a link or a file)")
    if staging.exists():
        shutil.rmtree(staging)  # a hidden folder of our own name: what an interrupted run left
    staging.mkdir(parents=True)
    try:
        table = selection_table(emb, r, evaluation)
        pq.write_table(table, staging / PARQUET_NAME, row_group_size=ROW_GROUP, compression="zstd",
                       write_statistics=False)
        names = sorted(pictures(staging)) if pictures is not None else []
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "tool_version": __version__,
                "inputs": list(inputs), "against": list(against), "embeddings": emb.digest,
                "dimension": emb.dim, "config": r.config, "levels": len(r.clusters),
                "clusters_per_level": list(r.levels), "counts": counts_of(emb, r), "entropy": r.entropy,
                "stats": r.stats, "pictures": names,
                "parquet_bytes": (staging / PARQUET_NAME).stat().st_size,
                "parquet_sha256": storage.sha256(staging / PARQUET_NAME)}
        atomic_write_bytes(staging / JSON_NAME, (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode(),
                           fsync=True)
        _swap_in(staging, d)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return meta


def _swap_in(staging: Path, d: Path) -> None:
    """Move the finished staging folder to ``d``; an old selection there goes only after the new one is in."""
    if not d.exists():
        os.replace(staging, d)
        return
    old = d.with_name(f".{d.name}.defm-old")
    if old.exists():
        shutil.rmtree(old)
    names = _ours(d) & {p.name for p in d.iterdir()}
    if any(d.iterdir()):
        os.replace(d, old)
    else:
        d.rmdir()
    os.replace(staging, d)
    if old.exists():
        for name in names:
            (old / name).unlink(missing_ok=True)
        old.rmdir()
