"""``defm-data embed INPUT --model M --out STORE``: the embeddings of every sample of a set or a mixture, as an
embedding store (the layout is in :mod:`defm_data.curate.store_manifest` and FORMAT.md).

The unit of work is one input shard: its samples are read in stored order, embedded in batches (reading and the
input path overlap the forward pass, :func:`~defm_data.eval.embedders.embed_batches`) and written as one Parquet
part under a temporary name, renamed, then committed by its record. So:

* **resume**: a rerun — after Ctrl-C, a full disk or ``kill -9`` — redoes only the parts without a record; a part
  depends only on its shard, the embedder, the dtype and the batch size, so it has the same bytes whoever writes it
  (this process, ``--workers N`` forked workers, a ``--part i/N`` job, a Ray task);
* **refusals**: the store's ``plan.json`` says what it is of; a run with another encoder (other weights, preset,
  size, order, mode), another dtype or batch size or device type, or over sets whose shards changed, is refused
  with what differs. ``--overwrite`` removes what the store itself wrote (and nothing else) and starts again;
* **parts**: ``--part i/N`` takes a contiguous slice of the parts and locks it (``fcntl``, like conversion
  parts); whichever part finishes last finds every record and writes the manifest, under a lock that the others
  wait for, so two parts never write it at once;
* **executors**: ``local`` (this process and ``workers − 1`` forked workers, :func:`defm_data.parallel.run_tasks`,
  one thread each) or ``ray`` (:func:`defm_data.convert.executors.ray.run_ray_tasks`: every node sees the inputs
  and the store at the same paths).

Samples that cannot be read are skipped and counted by reason (the part's record, the manifest's ``skipped``);
the loader gives them the status ``no_embedding``.
"""
from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import storage
from ..convert.plan import parse_part
from ..curate import store_manifest as sm
from ..curate.store import resolve_inputs
from ..format import outdir
from ..format.outdir import OutputError, OutputLock
from ..format.shards import sha256_file
from ..parallel import compute_threads, run_tasks, usable_cpus
from ..sets.reader import ReadErrors, iter_shard
from ..util import atomic_write_bytes, batched
from .embedders import Embedder, embed_batches, make_embedder

#: rows per Parquet row group of a part (a shard's vectors are written in pieces of this many)
ROW_GROUP_ROWS = 16384
#: the lock byte of the manifest step, far beyond any part's byte
_FINAL_BYTE = 1 << 40
EXECUTORS = ("local", "ray")
#: a shard that could not be opened or read is a failure of the run (retried by a rerun), not a part without rows
UNREADABLE = ("missing_shard", "unreadable_shard")


@dataclass
class EmbedSummary:
    """What one ``embed`` run did."""

    out: Path
    parts_total: int
    parts_in_run: int
    parts_done_before: int = 0
    parts_run: int = 0
    rows_written: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    finished: bool = False
    digest: str | None = None
    dim: int | None = None
    seconds: float = 0.0


# ---------------------------------------------------------------------------------------------------------
# one part

@dataclass(frozen=True)
class PartJob:
    """Everything a process needs to write part ``index`` (the embedder travels beside it)."""

    store: str
    index: int
    source: str
    shard: str  # the shard's location (path or URL)
    identity: str  # the plan's identity: a record from another plan is not this part's
    dtype: str
    batch_size: int
    dim: int
    metadata: tuple[tuple[str, Any], ...]


def _record_path(store: Path, i: int) -> Path:
    return store / sm.part_names(i)[1]


def load_record(store: Path, i: int, identity: str) -> dict[str, Any] | None:
    """Part ``i``'s record if the part is committed for this plan (record and file agree), else None."""
    p = _record_path(store, i)
    if not p.is_file():
        return None
    try:
        rec = sm.read_json_file(p, "part record")
    except sm.StoreError:
        return None
    f = store / sm.part_names(i)[0]
    if rec.get("identity") != identity or rec.get("part") != i or not f.is_file() \
            or f.stat().st_size != rec.get("bytes"):
        return None
    return rec


def write_part(embedder: Embedder, job: PartJob) -> dict[str, Any]:
    """Embed one shard into its part (temporary name, rename) and commit it with its record; returns the record."""
    store = Path(job.store)
    final = store / sm.part_names(job.index)[0]
    for name in sm.part_names(job.index):  # left by a run killed while it wrote this part (this run holds its lock)
        for stale in (store / sm.PARTS_DIR).glob(f".{Path(name).name}.*.tmp"):
            stale.unlink(missing_ok=True)
    tmp = final.with_name(f".{final.name}.{os.getpid()}.tmp")
    schema = sm.part_schema(job.dim, job.dtype, dict(job.metadata))
    errors = ReadErrors()
    rows = 0
    writer = pq.ParquetWriter(str(tmp), schema, compression="zstd", use_dictionary=["source"],
                              write_statistics=["source", "key"])
    try:
        keys: list[str] = []
        vecs: list[np.ndarray] = []

        def flush() -> None:
            if keys:
                writer.write_table(_table(schema, job.source, keys, np.concatenate(vecs)), row_group_size=len(keys))
                keys.clear()
                vecs.clear()

        samples = iter_shard(job.shard, errors=errors, with_seg=False)
        for batch, v in embed_batches(embedder, batched(samples, job.batch_size)):
            if v.ndim != 2 or v.shape[1] != job.dim:
                raise sm.StoreError(f"{storage.display(job.shard)}: the embedder gave vectors of shape {v.shape}, "
                                    f"expected (B, {job.dim})")
            keys.extend(s["key"] for s in batch)
            vecs.append(v.astype(job.dtype))
            rows += len(batch)
            if len(keys) >= ROW_GROUP_ROWS:
                flush()
        flush()
        lost = {r: n for r, n in errors.counts.items() if r in UNREADABLE}
        if lost:
            raise sm.StoreError(f"{storage.display(job.shard)}: cannot read the shard "
                                f"({'; '.join(errors.examples[r][0] for r in lost)}); nothing was committed for it, "
                                "rerun the same command to retry")
        writer.close()
        writer = None
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        sha = sha256_file(tmp)
        size = tmp.stat().st_size
        os.replace(tmp, final)
    finally:
        if writer is not None:
            writer.close()
        with contextlib.suppress(OSError):
            tmp.unlink()
    rec = {"part": job.index, "identity": job.identity, "rows": rows, "bytes": size, "sha256": sha,
           "skipped": dict(sorted(errors.counts.items())), "examples": errors.examples}
    rp = _record_path(store, job.index)
    atomic_write_bytes(rp, sm.canonical(rec) + b"\n", fsync=True, tmp_name=f".{rp.name}.{os.getpid()}.tmp")
    return rec


def _table(schema: pa.Schema, source: str, keys: list[str], vecs: np.ndarray) -> pa.Table:
    values = pa.array(np.ascontiguousarray(vecs).reshape(-1), type=schema.field("embedding").type.value_type)
    emb = pa.FixedSizeListArray.from_arrays(values, type=schema.field("embedding").type)
    return pa.table([pa.array([source] * len(keys), pa.string()), pa.array(keys, pa.string()), emb], schema=schema)


def _local_part(job: tuple[Embedder, PartJob]) -> dict[str, Any]:
    return write_part(*job)


def _ray_part(embedder: Embedder, job: PartJob, device: str | None) -> dict[str, Any]:
    """A Ray task: one CPU, so one thread for the numeric libraries; the embedder moves to the task's device."""
    with compute_threads(1):
        if device is not None:
            embedder = embedder.to(device)
        return write_part(embedder, job)


# ---------------------------------------------------------------------------------------------------------
# the whole store

def _check_out(out: Path, mixture: Any) -> None:
    if storage.is_remote(out):
        raise OutputError(f"{storage.display(out)}: an embedding store is written to a local folder (the inputs may "
                          "be URLs)")
    outdir.check_separate(out, [p for s in mixture.sources for p in s.paths if not storage.is_remote(p)])
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")


def _is_store(out: Path) -> bool:
    return (out / sm.PLAN_NAME).exists() or (out / sm.MANIFEST_NAME).exists()


def _refuse_foreign(out: Path) -> None:
    if out.is_dir() and not _is_store(out):
        entries = [e for e in os.listdir(out) if e != outdir.LOCK_NAME]
        if entries:
            raise OutputError(f"{out}: not empty and not an embedding store ({outdir.describe_entries(out)}); "
                              "nothing was changed. Choose an empty or new folder")


def remove_store(out: Path) -> list[str]:
    """Remove what the store at ``out`` wrote (manifest first, so it stops being complete at once); other files
    stay. Returns what went."""
    files = sm.owned_files(out)
    gone = []
    for rel in sorted(files, key=lambda p: (p != sm.MANIFEST_NAME, p)):
        if rel == outdir.LOCK_NAME:
            continue
        (out / rel).unlink(missing_ok=True)
        gone.append(rel)
    with contextlib.suppress(OSError):
        (out / sm.PARTS_DIR).rmdir()
    return gone


def _check_plan(out: Path, plan: dict[str, Any], overwrite: bool) -> None:
    """Refuse a store made with something else (unless ``overwrite``, which clears it); write the plan if new."""
    old = sm.read_plan(out) if (out / sm.PLAN_NAME).exists() else None
    if old is None and (out / sm.MANIFEST_NAME).exists():
        old = sm.read_manifest(out)
    if old is not None and sm.identity(old) != sm.identity(plan):
        if not overwrite:
            diff = "; ".join(sm.differences(old, plan))
            hint = (" (a registry name without --checkpoint is a new random initialisation every run)"
                    if str(plan["embedder"].get("source", "")).endswith("(random init)") else "")
            raise sm.StoreError(f"{out}: the store was made otherwise ({diff}){hint}; pass --overwrite to replace "
                                "it, or choose another --out")
        remove_store(out)
        old = None
    if old is None:
        with outdir.writing(out):
            (out / sm.PARTS_DIR).mkdir(parents=True, exist_ok=True)
            outdir.shared_write(out / sm.PLAN_NAME, sm.canonical(plan) + b"\n")


def _slice(n: int, part: tuple[int, int] | None) -> range:
    if part is None:
        return range(n)
    i, k = part
    return range(i * n // k, (i + 1) * n // k)


def embed_mixture(inputs: Any, model: Any, out: str | os.PathLike, *, checkpoint: Any = None,
                  preset: str | None = None, size: int | None = None, mode: str = "resize", order: str | None = None,
                  resample: str = "nearest", dtype: str = "float16", batch_size: int = 64, device: str = "cpu",
                  workers: int = 1, part: str | None = None, executor: str = "local", ray_address: str | None = None,
                  overwrite: bool = False, progress: bool = True) -> EmbedSummary:
    """Write (or resume) the embedding store ``out`` of ``inputs`` (a set, a list of sets, a mixture YAML/dict, or
    their URL; :func:`defm_data.curate.store.resolve_inputs`).

    ``model``: ``"thumbnail"``, an :class:`~defm_data.models.encoder.Encoder` or module, or anything
    :func:`~defm_data.load_encoder` takes (with ``checkpoint`` for a name). ``preset`` / ``size`` / ``order`` /
    ``mode`` / ``resample``: the input settings (default: the encoder's own; for ``thumbnail`` ``size`` is its
    side, 16). ``dtype``: ``float16`` (half the bytes; cosine similarities move by ~1e-3) or ``float32``.
    ``workers`` / ``part`` / ``executor`` / ``ray_address``: see the module docstring.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if executor not in EXECUTORS:
        raise sm.StoreError(f"unknown executor {executor!r}; expected one of {EXECUTORS}")
    if int(batch_size) < 1 or int(workers) < 1:
        raise sm.StoreError(f"--batch-size and --workers must be >= 1, got {batch_size} and {workers}")
    if dtype not in sm.DTYPES:
        raise sm.StoreError(f"--dtype must be one of {sm.DTYPES}, got {dtype!r}")
    cuda = str(device).startswith("cuda")
    if cuda and executor == "local" and workers > 1:
        raise sm.StoreError("--device cuda runs one process per GPU: leave --workers at 1 and run one --part i/N per "
                            "GPU (CUDA_VISIBLE_DEVICES), or use --executor ray")
    part_slice = parse_part(part)
    if overwrite and part_slice is not None:
        raise sm.StoreError(f"{out}: --overwrite replaces the whole store and cannot be combined with --part")
    mixture = resolve_inputs(inputs)
    _check_out(out, mixture)
    _refuse_foreign(out)
    # on Ray the embedder is shipped on the CPU and moved to the device in each task
    embedder = make_embedder(model, checkpoint=checkpoint, preset=preset, size=size, mode=mode, order=order,
                             resample=resample, device=None if executor == "ray" else device)
    described = embedder.describe()
    compute = {"batch_size": int(batch_size), "device": "cuda" if cuda else str(device).split(":")[0]}
    plan = sm.new_plan(described, dtype, compute, sm.describe_inputs(mixture))
    ident = sm.identity(plan)
    parts = plan["parts"]
    mine = _slice(len(parts), part_slice)
    summary = EmbedSummary(out=out, parts_total=len(parts), parts_in_run=len(mine), dim=int(described["dim"]))
    outdir.make_dir(out)
    lock = OutputLock(out, mine.start, mine.stop if part_slice else None, what="a second embed") if len(mine) \
        else OutputLock(out, _FINAL_BYTE, _FINAL_BYTE + 1, what="embed", wait=True)
    with lock:
        _check_plan(out, plan, overwrite)
        todo = [i for i in mine if load_record(out, i, ident) is None]
        summary.parts_done_before = len(mine) - len(todo)
        jobs = [_job(out, plan, ident, mixture, i, summary.dim) for i in todo]
        from tqdm import tqdm

        pending = set(todo)
        bar = tqdm(total=sum(parts[i]["num_samples"] for i in mine), unit="img", desc="embed", disable=not progress,
                   initial=sum(parts[i]["num_samples"] for i in mine if i not in pending), dynamic_ncols=True)

        def on_result(j: int, rec: dict[str, Any]) -> None:
            if not (out / sm.part_names(jobs[j].index)[0]).is_file():
                raise sm.StoreError(f"{out}: part {jobs[j].index} was written where this process cannot see it; the "
                                    "Ray workers must write to a file system the driver shares")
            summary.parts_run += 1
            summary.rows_written += int(rec["rows"])
            for reason, n in rec["skipped"].items():
                summary.skipped[reason] = summary.skipped.get(reason, 0) + int(n)
            bar.update(parts[jobs[j].index]["num_samples"])

        try:
            with outdir.writing(out):
                if executor == "ray":
                    from ..convert.executors.ray import run_ray_tasks

                    run_ray_tasks(_ray_part, [(job, device) for job in jobs], on_result, shared=(embedder,),
                                  address=ray_address, what=lambda j: f"part {jobs[j].index} ({jobs[j].shard})",
                                  num_gpus=1 if cuda else 0)
                else:
                    procs = max(1, min(int(workers), usable_cpus(), len(jobs)))
                    run_tasks(_local_part, [(embedder, job) for job in jobs], processes=procs, on_result=on_result)
        finally:
            bar.close()
        with outdir.writing(out), OutputLock(out, _FINAL_BYTE, _FINAL_BYTE + 1, what="embed", wait=True):
            man = _finish(out, plan, ident)
    if man is not None:
        summary.finished, summary.digest = True, man["digest"]
    summary.seconds = time.perf_counter() - t0
    return summary


def _job(out: Path, plan: dict[str, Any], ident: str, mixture: Any, i: int, dim: int) -> PartJob:
    p = plan["parts"][i]
    src = mixture.sources[p["source"]]
    loc = src.paths[p["set"]]
    # contents only, no location: a set embedded from its copy on S3 gives the same bytes as from a local disk
    meta = (("identity", ident), ("part", i), ("source", src.name), ("shard", p["shard"]),
            ("shard_sha256", p["sha256"]))
    return PartJob(str(out), i, src.name, str(storage.join(loc, p["shard"])), ident, plan["dtype"],
                   int(plan["compute"]["batch_size"]), dim, meta)


def _finish(out: Path, plan: dict[str, Any], ident: str) -> dict[str, Any] | None:
    """Write the manifest when every part has its record (called under the manifest lock); the manifest, or None
    while parts are missing."""
    if (out / sm.MANIFEST_NAME).exists():
        m = sm.read_manifest(out)
        if sm.identity(m) == ident:
            return m
    records = []
    for i in range(len(plan["parts"])):
        rec = load_record(out, i, ident)
        if rec is None:
            return None
        records.append(rec)
    man = sm.new_manifest(plan, records, int(plan["embedder"]["dim"]))
    atomic_write_bytes(out / sm.MANIFEST_NAME, sm.canonical(man) + b"\n", fsync=True,
                       tmp_name=f".{sm.MANIFEST_NAME}.{os.getpid()}.tmp")
    return man


__all__ = ["EmbedSummary", "embed_mixture", "load_record", "remove_store", "write_part"]
