"""``verify``: recount, rehash and decode every sample of a set, and check the index against the shards.

Any mismatch is a failure: a shard's size or sha256 against the manifest, the index file's sha256 against the
manifest (where the manifest records it), a sample that fails the record validator or does not decode, a record
whose valid fraction, minimum or maximum is not what its depth decodes to, and every ``index.parquet`` row
against the tar itself — the same samples in the same order, each at the row's offset with the row's size and
key, its other columns equal to what the record says.

How it scales: the index is read once, in batches (:mod:`.verify_index`), and each shard's rows go to a file of
their own in the pass's journal; then every shard is one task (:mod:`.passes`) that reads the shard once — the
same read hashes it and decodes it — and compares it with its rows. Tasks run here, in forked workers
(``workers``), as Ray tasks (``executor="ray"``), or a slice at a time (``part="i/N"``); their results, saved as
they finish, make an interrupted run resume where it stopped and the parts add up to one report, the same
report whichever way it ran.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from .. import storage
from ..convert.units import index_row
from ..format.manifest import (INDEX_NAME, MANIFEST_NAME, ManifestError, atomic_write_json, load_manifest,
                               resolve_set_dir)
from ..format.sample import depth_summary
from ..format.outdir import OutputError
from ..format.shards import sha256_file
from .passes import Journal, PassError, PassOptions, file_identity, run_pass
from .reader import IndexRow, ReadErrors, ShardRead, scan_shard
from .verify_index import ROWS_DIR, IndexCheck, check_index

log = logging.getLogger("defm_data.sets.verify")

VERIFY_VERSION = 2
_MAX_ROW_PROBLEMS = 5  # per shard: the first few index disagreements are listed, then a count
REPORT_FILE = "report.json"


@dataclass
class VerifyReport:
    set_dir: Path | str
    shards_checked: int = 0
    samples_checked: int = 0
    problems: list[str] = field(default_factory=list)
    #: shards whose result an interrupted run (or another --part) had already saved
    shards_reused: int = 0
    #: False for a --part run whose report covers only its own slice (the others have not all run yet)
    complete: bool = True
    shards_total: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict[str, Any]:
        return {"set_dir": str(self.set_dir), "shards_checked": self.shards_checked,
                "samples_checked": self.samples_checked, "problems": self.problems, "shards_total": self.shards_total}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        return a is not None and b is not None and np.float32(a) == np.float32(b)
    return a == b


def _sample_problems(sample: dict[str, Any], row: dict[str, Any] | None) -> list[str]:
    """What is wrong with one decoded sample: its record's summary against its depth, its index row."""
    out = []
    meta, depth = sample["meta"], sample["depth"]
    if not np.isfinite(depth).all() or (depth < 0).any():
        out.append("has non-finite or negative depth")
    for f, v in depth_summary(depth, median=False).items():  # the median would cost more than the decode
        if not math.isclose(v, meta[f], rel_tol=1e-9, abs_tol=0.0):
            out.append(f"{f} decodes to {v:.9g}, record says {meta[f]!r}")
    if row is not None:
        expected = index_row(meta)
        bad = [c for c, v in expected.items() if not _same(v, row.get(c))]
        if bad:
            out.append(f"index row disagrees with the record in {bad}")
    return out


def _check_samples(sp: str, s: dict, rows: list[dict[str, Any]] | None, problems: list[str],
                   read: ShardRead) -> int:
    """Decode one shard (hashing it in the same read) and compare it with its index rows (None: no usable
    index); returns the number of samples that decoded."""
    errors = ReadErrors()
    hints = None if rows is None else [IndexRow(r["key"], r["offset"], r["size"]) for r in rows
                                       if r["key"] is not None and r["offset"] is not None and r["size"] is not None]
    rows = rows or []
    found = []
    decoded = 0
    by_range = {(r["key"], r["offset"], r["size"]): r for r in rows}
    for ss in scan_shard(sp, errors=errors, rows=hints, read=read):
        t = ss.tar
        found.append((t.key, t.offset, t.size))
        if ss.sample is None:
            continue
        decoded += 1
        for p in _sample_problems(ss.sample, by_range.get((t.key, t.offset, t.size))):
            problems.append(f"{sp}: {t.key}: {p}")
    for reason, n in errors.counts.items():
        problems.append(f"{sp}: {n} × {reason} ({errors.examples[reason][0]})")
    if len(found) != s["num_samples"]:
        problems.append(f"{sp}: {len(found)} samples in the tar, manifest says {s['num_samples']}")
    if decoded != len(found):
        problems.append(f"{sp}: {len(found) - decoded} of {len(found)} samples do not decode")
    indexed = [(r["key"], r["offset"], r["size"]) for r in rows]
    if hints is not None and indexed != found:
        diffs = [f"index {a} vs tar {b}" for a, b in zip(indexed, found) if a != b]
        if len(indexed) != len(found):
            diffs.append(f"{len(indexed)} index rows, {len(found)} samples in the tar")
        more = f" (+{len(diffs) - _MAX_ROW_PROBLEMS} more)" if len(diffs) > _MAX_ROW_PROBLEMS else ""
        problems.append(f"{sp}: index rows (key, offset, size) differ from the tar: "
                        f"{'; '.join(diffs[:_MAX_ROW_PROBLEMS])}{more}")
    return decoded


@dataclass(frozen=True)
class _Job:
    """What every shard task needs: the set, whether to decode, where its index rows are (None: no usable
    index)."""

    set_dir: str
    decode: bool
    rows_dir: str | None


def _load_rows(job: _Job, pos: int) -> list[dict[str, Any]] | None:
    if job.rows_dir is None:
        return None
    p = Path(job.rows_dir) / f"{pos:06d}.arrow"
    if not p.exists():
        return []
    with pa.memory_map(str(p)) as src:
        rows = pa.ipc.open_file(src).read_all().to_pylist()
    rows.sort(key=lambda r: (r["offset"] is None, r["offset"] or 0))
    return rows


def _verify_shard(job: _Job, task: tuple[int, dict[str, Any]]) -> dict[str, Any]:
    """One shard: present, a regular file, its size and sha256, and (``decode``) its samples against its rows.
    Runs in this process, a worker or a Ray task."""
    pos, s = task
    sp = storage.join(job.set_dir if storage.is_remote(job.set_dir) else Path(job.set_dir), s["path"])
    identity = file_identity(sp)
    result: dict[str, Any] = {"identity": identity, "decoded": 0, "problems": []}
    if not storage.exists(sp):
        result["problems"] = [f"{sp}: missing"]
        return result
    if not storage.is_remote(sp) and not Path(sp).is_file():  # also keeps a FIFO or a device from being read
        result["problems"] = [f"{sp}: not a regular file"]
        return result
    read = ShardRead()
    decode_problems: list[str] = []
    if job.decode:
        result["decoded"] = _check_samples(sp, s, _load_rows(job, pos), decode_problems, read)
    size = read.size if read.size is not None else storage.size_of(sp)
    digest = read.sha256 if read.sha256 is not None else sha256_file(sp)
    problems = []
    if size != s["bytes"]:
        problems.append(f"{sp}: {size} bytes, manifest says {s['bytes']}")
    if digest != s["sha256"]:
        problems.append(f"{sp}: sha256 {digest[:12]}…, manifest says {s['sha256'][:12]}…")
    result["problems"] = problems + decode_problems
    return result


def journal_root() -> Path:
    env = os.environ.get("DEFM_PASS_JOURNALS")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "passes"


def default_journal(set_dir: Path | str, name: str) -> Path:
    """``<set>/.defm-<name>`` for a local set this process may write (so ``--part`` runs on a shared file system
    find each other), else a folder of the node's cache named after the set's location."""
    if not storage.is_remote(set_dir):
        d = Path(set_dir)
        if os.access(d, os.W_OK | os.X_OK):
            return d / f".defm-{name}"
        where = os.path.realpath(d)
    else:
        where = storage.display(set_dir)
    return journal_root() / f"{name}-{hashlib.sha256(where.encode()).hexdigest()[:16]}"


def verify_set(path: str | Path, *, decode: bool = True, progress: bool = False, workers: int = 1,
               part: str | None = None, executor: str = "local", ray_address: str | None = None,
               journal: str | Path | None = None) -> VerifyReport:
    """Verify the set at ``path`` (see the module docstring). ``journal``: where the per-shard results go (default
    :func:`default_journal`); it is removed once the whole set is verified."""
    opts = PassOptions(workers=workers, part=part, executor=executor, ray_address=ray_address, progress=progress)
    d = resolve_set_dir(path)
    rep = VerifyReport(d)
    try:
        m = load_manifest(d)
        manifest_bytes = storage.local_copy(storage.join(d, MANIFEST_NAME)).read_bytes()
    except (ManifestError, OSError, storage.StorageError) as e:
        rep.problems.append(str(e))
        return rep
    shards = m["shards"]
    rep.shards_total = len(shards)
    idx_path = storage.join(d, m.get("index", INDEX_NAME))
    fingerprint = {"pass": "verify", "version": VERIFY_VERSION, "decode": decode,
                   "manifest": hashlib.sha256(manifest_bytes).hexdigest(), "index": file_identity(idx_path)}
    try:
        jr = Journal(journal if journal is not None else default_journal(d, "verify"), fingerprint,
                     subfolders=(ROWS_DIR,)).open()
    except OutputError as e:
        if journal is not None or part is not None:
            raise PassError(f"{e}; --journal names a folder this run (and every other --part) can write") from None
        # nowhere to keep results for a later run: this run keeps them in a temporary folder of its own
        log.warning("%s; the results of this verify are kept in a temporary folder (an interrupted run starts "
                    "again)", e)
        scratch = tempfile.TemporaryDirectory(prefix="defm-verify-")
        jr = Journal(scratch.name, fingerprint, subfolders=(ROWS_DIR,)).open()
        journal = scratch.name  # removed with ``scratch`` when this function returns
    with jr.merging():
        (jr.folder / REPORT_FILE).unlink(missing_ok=True)  # a finished pass's report: this is a new pass
        index: IndexCheck = check_index(idx_path, m, jr.folder / ROWS_DIR, rows=decode)
    job = _Job(str(d), decode, str(jr.folder / ROWS_DIR) if index.usable and decode else None)
    tasks = list(enumerate(shards))
    mine = opts.task_range(len(tasks))

    def same_file(i: int, r: dict[str, Any]) -> bool:
        return r.get("identity") == file_identity(storage.join(d, shards[i]["path"]))

    progress_ = run_pass(_verify_shard, job, tasks, jr, opts=opts, weights=[s["num_samples"] for s in shards],
                         desc="verify", reusable=same_file, what="verify")
    rep.shards_reused = progress_.reused
    with jr.merging():
        report = jr.folder / REPORT_FILE
        have_all = progress_.complete and all(jr.path(i).exists() for i in range(len(tasks)))
        if not have_all and report.exists():  # another part finished the pass (and merged ours) meanwhile
            return _from_json(report, rep)
        rep.complete = have_all
        rep.problems += index.problems
        for i in (range(len(tasks)) if have_all else mine):
            r = jr.load(i)
            if r is None:
                raise PassError(f"{jr.path(i)}: unreadable result; rerun the same command")
            rep.shards_checked += 1
            rep.problems += r["problems"]
            rep.samples_checked += r["decoded"]
        if have_all:
            if decode and rep.samples_checked != m["num_samples"]:
                rep.problems.append(f"{d}: {rep.samples_checked} samples decoded, manifest says {m['num_samples']}")
            jr.clear(keep_fingerprint=True)
            if part is not None:  # the parts that finish later print this one
                atomic_write_json(report, rep.to_json())
    if have_all and part is None and journal is None:
        _remove_journal(jr.folder)
    return rep


def _from_json(report: Path, rep: VerifyReport) -> VerifyReport:
    import json

    data = json.loads(report.read_text())
    rep.shards_checked, rep.samples_checked = data["shards_checked"], data["samples_checked"]
    rep.problems, rep.complete = list(data["problems"]), True
    return rep


def _remove_journal(folder: Path) -> None:
    """The default journal of a finished pass: its report, fingerprint and locks, then the folder (only if that
    leaves it empty)."""
    for n in (REPORT_FILE, "pass.json", ".defm-lock", ".merge-lock"):
        (folder / n).unlink(missing_ok=True)
    try:
        folder.rmdir()
    except OSError:
        pass
