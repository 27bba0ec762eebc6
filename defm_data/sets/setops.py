"""``shard``: build a new set from existing sets or conversion parts.

Merge several sets (or the part folders of a ``--part i/N`` conversion), split off a validation set, subsample to
a target count, or re-pack to another shard size. Samples are copied member for member (no re-encoding), so
the result decodes bit-identically; the new set gets a fresh manifest and index. Selection is by a seeded hash of
the key, so it does not depend on input order or shard layout.

Inputs are checked before anything is built: every input shard's size and sha256 against its manifest (or unit
record), and every sample through the readers' validator and decoder. A damaged shard refuses the operation
unless ``skip_corrupt``; then its readable samples are kept. A sample that fails to read or validate is never
copied: it is counted in the new manifest's ``skipped`` (reason ``corrupt_input``, with examples).

Two passes, each a task per shard (:mod:`.passes`: here, in workers, on Ray; resumable after ``kill -9``):
the first reads every input shard once, hashing and decoding it (:mod:`.shard_scan`; ``--part i/N`` runs a slice
of it), the decisions are made on columns (:mod:`.shard_layout`), and the second writes every new shard from
the byte ranges the first recorded (:mod:`.shard_write`). The passes keep their results in a work folder beside
the output, ``.<out>.defm-work``, removed once the new set is in place.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..format import manifest as mf
from ..format import outdir
from ..format.bounded import load_json, parse_json, read_location
from ..format.limits import max_manifest_bytes
from ..format.outdir import LOCK_NAME, OutputLock
from ..convert.units import UNITS_DIR
from .passes import (MERGE_LOCK, PASS_FILE, Journal, PassOptions, PassProgress, digest_of, file_identity,
                     run_pass)
from .reader import ReadErrors
from .shard_layout import SelectionError, ShardCutter, repeated_keys, select
from .shard_scan import SCAN_DIR, SPOOL_DIR, ScanJob, column, merged_errors, read_scan, scan_input, spool_path
from .shard_write import FRAGMENTS_DIR, LAYOUT_DIR, BuildJob, finish_set, save_layout, write_shard
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT
from ..errors import DefmError
from .. import storage

CORRUPT_INPUT = "corrupt_input"
SHARD_VERSION = 1
WORK_SUFFIX = ".defm-work"
BUILD_PREFIX = "build-"
WORK_SUBFOLDERS = (SCAN_DIR, SPOOL_DIR, LAYOUT_DIR)


class SetOpError(DefmError):
    pass


@dataclass
class SetInput:
    directory: Path | str
    shards: list[Path | str]
    source: str
    manifest: dict | None
    recorded: list[dict] = field(default_factory=list)  # each shard's path, bytes, sha256 as its writer recorded


def open_input(path: str | Path) -> SetInput:
    d = mf.resolve_set_dir(path)
    if storage.is_remote(d):
        return _open_remote_input(str(d))
    if (d / mf.MANIFEST_NAME).exists():
        m = mf.load_manifest(d)
        return SetInput(d, [d / s["path"] for s in m["shards"]], m["source"], m, m["shards"])
    units = sorted((d / UNITS_DIR).glob("unit-*.json"))
    if not units:
        raise SetOpError(f"{d}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source, recorded = [], "", []
    for u in units:
        try:
            rec = load_json(u, max_bytes=max_manifest_bytes(), what="unit record")
            part = [s for s in rec["shards"] if isinstance(s, dict)]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SetOpError(f"{u}: unreadable unit record ({e})") from e
        bad = [s.get("path") for s in part if not mf.safe_relative_path(s.get("path"))]
        if bad:
            raise SetOpError(f"{u}: unsafe shard path {bad[0]!r}")
        paths = [d / s["path"] for s in part]
        shards += paths
        recorded += part
    plan = d / ".plan" / "plan.json"
    if plan.exists():
        try:
            source = str(load_json(plan, max_bytes=max_manifest_bytes(), what="plan")["spec"]["source"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SetOpError(f"{plan}: unreadable plan ({e})") from e
    return SetInput(d, shards, source, None, recorded)


def _damage(sp: str | Path, rec: dict, result: dict[str, Any]) -> str | None:
    """Why an input shard is damaged (missing, not a file, its size or sha256 not what its writer recorded)."""
    if result["state"] != "ok":
        return f"{sp}: {result['state']}"
    if result["size"] != rec.get("bytes"):
        return f"{sp}: {result['size']} bytes, its manifest says {rec.get('bytes')}"
    if result["sha256"] != rec.get("sha256"):
        return f"{sp}: sha256 differs from its manifest's"
    return None


def _refuse_damaged(problems: list[str]) -> SetOpError:
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    return SetOpError(f"{problems[0]}{more}; run `defm-data verify` on the input, or pass --skip-corrupt to keep "
                      "the samples that still read")


def _corrupt_skips(damaged: list[str], errors: ReadErrors) -> dict:
    """The new manifest's ``skipped`` entry for what was left out: samples counted, damaged shards as examples."""
    if not damaged and not errors.total:
        return {}
    examples = [f"damaged shard {p}" for p in damaged]
    examples += [f"{reason}: {ex}" for reason, exs in errors.examples.items() for ex in exs]
    return {CORRUPT_INPUT: {"count": errors.total, "examples": examples[:mf.MAX_EXAMPLES]}}


#: a selection over the inputs' samples: given the first pass's table of one input shard (its samples that read,
#: in order: key, origin, index columns), which of them the new sets may take
RowFilter = Callable[[pa.Table], np.ndarray]


def build_set(inputs: Iterable[str | Path], out: str | Path, *, samples_per_shard: int = DEFAULT_MAX_COUNT,
              max_shard_bytes: int = DEFAULT_MAX_BYTES, target_count: int | None = None,
              val_fraction: float = 0.0, val_out: str | Path | None = None, seed: int = 0,
              overwrite: bool = False, name: str | None = None, skip_corrupt: bool = False,
              progress: bool = False, workers: int = 1, part: str | None = None, executor: str = "local",
              ray_address: str | None = None, keep: RowFilter | None = None,
              on_pass: Callable[[str, PassProgress], None] | None = None,
              selection: str | Path | None = None) -> dict[str, dict]:
    """Returns the manifests written ({"out": ..., "val": ...}); empty for a ``part`` whose slice is done while
    other parts' are not (the part that finishes last, or a run without ``part``, builds the sets).

    ``workers``, ``part``, ``executor``, ``ray_address``: where the passes run (:class:`.passes.PassOptions`);
    ``keep``: a :data:`RowFilter` narrowing the samples the split and the subsample choose from; ``on_pass(name,
    progress)`` hears how far each pass got (how many of its tasks an interrupted run had finished).
    ``selection``: only the samples a ``defm-data curate`` selection keeps; the new manifest counts the others by
    the selection's reasons."""
    opts = PassOptions(workers=workers, part=part, executor=executor, ray_address=ray_address, progress=progress)
    ins = [open_input(p) for p in inputs]
    if not ins:
        raise SetOpError("no inputs")
    if val_fraction and val_out is None:
        raise SetOpError("--val-fraction needs --val-out")
    if not 0 <= val_fraction < 1:
        raise SetOpError("--val-fraction must be in [0, 1)")
    if target_count is not None and target_count < 0:
        raise SetOpError("--target-count must be >= 0")
    # the outputs are checked before any input is read: a refusal costs nothing and touches nothing
    if val_fraction:
        outdir.check_separate(val_out, [out], flag="--val-out")
    for od, flag in [(_location(out), "--out")] + ([(_location(val_out), "--val-out")] if val_fraction else []):
        _check_target(od, ins, overwrite, flag=flag)
    chosen = _selected(ins, selection) if selection is not None else None
    work = _work_dir(_location(out))
    if not storage.is_remote(out):
        outdir.check_separate(work, [i.directory for i in ins])
    shards = [(sp, rec) for inp in ins for sp, rec in zip(inp.shards, inp.recorded)]
    jr = Journal(work, {"pass": "shard", "version": SHARD_VERSION, "seed": seed,
                        "inputs": [[str(i.directory), digest_of(i.recorded)] for i in ins]},
                 subfolders=WORK_SUBFOLDERS).open()

    def refuse_at_once(i: int, result: dict[str, Any]) -> None:
        why = _damage(shards[i][0], shards[i][1], result)
        if why is not None and not skip_corrupt:
            raise _refuse_damaged([why])

    try:
        done = run_pass(scan_input, ScanJob(str(work), seed), [(i, str(sp)) for i, (sp, _) in enumerate(shards)], jr,
                        opts=opts, weights=[int(rec.get("num_samples") or 0) for _, rec in shards],
                        desc="check inputs", unit="sample", on_result=refuse_at_once,
                        reusable=lambda i, r: r.get("identity") == file_identity(shards[i][0]), what="shard")
    except SetOpError:
        if part is None:
            _remove_work(jr)
        raise
    if on_pass is not None:
        on_pass("check inputs", done)
    if not done.complete:
        return {}
    with jr.merging():
        results = [jr.load(i) for i in range(len(shards))]
        if any(r is None for r in results):  # another part built the sets meanwhile (and removed its work)
            return {}
        try:
            written = _decide_and_write(ins, out, val_out, jr, shards, results, opts, samples_per_shard,
                                        max_shard_bytes, target_count, val_fraction, seed, overwrite, name,
                                        skip_corrupt, keep, on_pass, chosen)
        except SetOpError:
            _remove_work(jr)
            raise
        _remove_work(jr)
    return written


def _decide_and_write(ins: list[SetInput], out: str | Path, val_out: str | Path | None, jr: Journal,
                      shards: list[tuple[str | Path, dict]], results: list[dict[str, Any]], opts: PassOptions,
                      sps: int, msb: int, target_count: int | None, val_fraction: float, seed: int, overwrite: bool,
                      name: str | None, skip_corrupt: bool, keep: RowFilter | None,
                      on_pass: Callable[[str, PassProgress], None] | None,
                      chosen: "_Chosen | None") -> dict[str, dict]:
    work = jr.folder
    damaged = [why for (sp, rec), r in zip(shards, results) if (why := _damage(sp, rec, r)) is not None]
    if damaged and not skip_corrupt:
        raise _refuse_damaged(damaged)
    corrupt = _corrupt_skips(damaged, merged_errors(results))
    n_in = len(shards)
    starts = np.zeros(n_in + 1, np.int64)
    np.cumsum([r["rows"] for r in results], out=starts[1:])

    def keys_of(rows: np.ndarray) -> list[str]:
        """The keys of some rows (in the order given), each input shard's key column read once."""
        inp = np.searchsorted(starts, rows, side="right") - 1
        out: list[str] = [""] * len(rows)
        for i in np.unique(inp):
            at = np.flatnonzero(inp == i)
            keys = read_scan(work, int(i), ["key"]).column(0).take(pa.array(rows[at] - starts[i])).to_pylist()
            for j, k in zip(at, keys):
                out[j] = k
        return out

    hashes = column(work, starts, "hash", np.uint64)
    mask = np.ones(len(hashes), bool)
    filters = [f for f in (keep, chosen.row_filter() if chosen is not None else None) if f is not None]
    for f in filters:
        mask &= np.concatenate([np.asarray(f(read_scan(work, i)), bool) for i in range(n_in)] or [mask])
    if filters:
        rows_in = np.flatnonzero(mask)
        repeated = repeated_keys(hashes[rows_in], lambda rows: keys_of(rows_in[rows]))
    else:
        repeated = repeated_keys(hashes, keys_of)
    if repeated:
        raise SetOpError("the inputs share sample keys; merging them would duplicate samples")
    try:
        sel = select(hashes, mask, val_fraction=val_fraction, target_count=target_count, keys_of=keys_of)
    except SelectionError as e:
        raise SetOpError(str(e)) from None
    sources = sorted({i.source for i in ins})
    src = name or (sources[0] if len(sources) == 1 else "+".join(sources))
    skipped: dict = {}
    for inp in ins:
        if inp.manifest:
            mf.merge_skips(skipped, inp.manifest.get("skipped", {}))
    mf.merge_skips(skipped, corrupt)
    roles = {"out": (_location(out), sel.out)}
    if val_fraction and sel.val.any():
        roles["val"] = (_location(val_out), sel.val)
    sources_local = tuple(str(spool_path(work, i)) if storage.is_remote(sp) else str(sp)
                          for i, (sp, _) in enumerate(shards))
    cuts_of = _cut_roles(work, starts, {role: wanted for role, (_, wanted) in roles.items()}, sps, msb)
    written = {}
    for role, (od, wanted) in roles.items():
        rows = np.flatnonzero(wanted)
        cuts = cuts_of[role]
        save_layout(work, role, rows, cuts, starts)
        plan = _RolePlan(role, src.replace("+", "_"), cuts, digest_of([jr.fingerprint, role, sps, msb,
                                                                        _array_digest(rows)]),
                         sources_local, opts)
        options = {"inputs": [str(i.directory) for i in ins], "seed": seed, "role": role,
                   "target_count": target_count, "val_fraction": val_fraction}
        dropped = {}
        if chosen is not None:
            dropped = chosen.dropped if role == "out" else {}
            options["selection"] = {**chosen.record, "dropped": dropped}
        written[role] = _write(ins, od, plan, work, src, options, skipped, dropped, overwrite, on_pass)
    return written


def _cut_roles(work: Path, starts: np.ndarray, wanted: dict[str, np.ndarray], sps: int,
               msb: int) -> dict[str, np.ndarray]:
    """Each new set's shard cuts, from one input shard's sizes at a time."""
    cutters = {role: ShardCutter(max_count=sps, max_bytes=msb) for role in wanted}
    for i in range(len(starts) - 1):
        t = read_scan(work, i, ["out_size", "estimate"])
        size, est = t.column(0).to_numpy(), t.column(1).to_numpy()
        for role, mask in wanted.items():
            m = mask[starts[i]:starts[i + 1]]
            cutters[role].feed(size[m], est[m])
    return {role: c.cuts() for role, c in cutters.items()}


def _array_digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


@dataclass(frozen=True)
class _RolePlan:
    """One new set to write: its shards' cut of the chosen rows, and where the passes run."""

    role: str
    prefix: str
    cuts: np.ndarray
    digest: str
    sources: tuple[str, ...]
    opts: PassOptions


def _build(work: Path, plan: _RolePlan, od: Path, src: str, options: dict, skipped: dict, dropped: dict[str, int],
           on_pass: Callable[[str, PassProgress], None] | None) -> dict:
    """Write the role's shards into ``od`` (a staging folder) as tasks, then its index and manifest."""
    build_dir = work / f"{BUILD_PREFIX}{plan.role}"
    jr = Journal(build_dir, {"pass": "shard-build", "layout": plan.digest, "into": str(od)},
                 subfolders=(FRAGMENTS_DIR,)).open()
    job = BuildJob(str(work), plan.role, str(od), plan.prefix, plan.sources, str(build_dir / FRAGMENTS_DIR))
    n = len(plan.cuts) - 1
    counts = np.diff(plan.cuts).tolist()
    whole = replace(plan.opts, part=None)  # one process writes the new sets: every part's first pass is in
    done = run_pass(write_shard, job, list(range(n)), jr, opts=whole, weights=counts, desc=f"write {plan.role}",
                    reusable=lambda j, r: _has(od / r["path"], r["bytes"]), what="shard")
    if on_pass is not None:
        on_pass(f"write {plan.role}", done)
    infos = [jr.load(j) for j in range(n)]
    names = {i["path"] for i in infos}  # type: ignore[index]
    for p in od.glob(f"{plan.prefix}-*.tar"):  # shards of an earlier layout left by an interrupted attempt
        if p.name not in names:
            p.unlink()
    return finish_set(od, build_dir / FRAGMENTS_DIR, infos, source=src, options=options, skipped=skipped,  # type: ignore[arg-type]
                      dropped=dropped, extra={"built_by": "defm-data shard"})


def _has(p: Path, size: int) -> bool:
    try:
        return p.stat().st_size == size
    except OSError:
        return False


def _work_dir(od: str | Path) -> Path:
    """Where the passes keep their results: ``.<out>.defm-work`` beside a local output, beside the local staging
    folder of a remote one."""
    if storage.is_remote(od):
        from ..storage.upload import staging_dir

        staged = staging_dir(str(od))
        return staged.with_name(f"{staged.name}{WORK_SUFFIX}")
    od = Path(od)
    return od.parent / f".{od.name}{WORK_SUFFIX}"


def _remove_work(jr: Journal) -> None:
    for sub in [d for d in os.listdir(jr.folder) if d.startswith(BUILD_PREFIX)] if jr.folder.is_dir() else []:
        b = Journal(jr.folder / sub, {}, subfolders=(FRAGMENTS_DIR,))
        b.clear()
        for n in (LOCK_NAME, MERGE_LOCK):
            (b.folder / n).unlink(missing_ok=True)
        _rmdir_quietly(b.folder)
    jr.clear()
    for n in (LOCK_NAME, MERGE_LOCK):
        (jr.folder / n).unlink(missing_ok=True)
    _rmdir_quietly(jr.folder)


@dataclass(frozen=True)
class _Chosen:
    """What a ``defm-data curate`` selection keeps of the inputs: the kept keys (one Arrow column, not a Python
    set of strings), what the manifest records of it, and the others by reason."""

    kept: pa.Array
    record: dict
    dropped: dict[str, int]

    def row_filter(self) -> RowFilter:
        return lambda t: np.asarray(pc.is_in(t.column("key"), value_set=self.kept).to_numpy(zero_copy_only=False),
                                    bool)


def _selected(ins: list[SetInput], selection: str | Path) -> _Chosen:
    """Checked against every input's index before any shard is read."""
    from ..format.selection import SelectionError, open_selection

    sel = open_selection(selection)
    kept: list[pa.Array] = []
    dropped: dict[str, int] = {}
    for inp in ins:
        where = storage.display(str(inp.directory))
        if inp.manifest is None:
            raise SelectionError(f"{where}: a conversion part has no manifest for a selection to name; finish "
                                 "the conversion (or merge its parts with shard) first")
        keys = mf.read_index(storage.join(inp.directory, inp.manifest.get("index", mf.INDEX_NAME)), ["key"],
                             max_rows=int(inp.manifest["num_samples"])).column("key")
        t = sel.set_table(inp.manifest, keys, where, ("key", "keep", "reason"))
        kept.append(t.filter(t.column("keep")).column("key").combine_chunks().cast(pa.string()))
        for reason, n in zip(*_value_counts(t.column("reason").drop_null())):
            dropped[reason] = dropped.get(reason, 0) + n
    return _Chosen(pa.concat_arrays(kept) if kept else pa.array([], pa.string()),
                   {"path": storage.display(str(selection)), "digest": sel.digest}, dropped)


def _value_counts(col: pa.ChunkedArray) -> tuple[list, list]:
    vc = pc.value_counts(col)
    return vc.field("values").to_pylist(), vc.field("counts").to_pylist()


def _location(p: str | Path) -> str | Path:
    """A URL stays a string (``Path`` would fold ``s3://`` into ``s3:/``); a local path becomes a Path."""
    return p if storage.is_remote(p) else Path(p)


def _check_target(od: Path, ins: list[SetInput], overwrite: bool, *, flag: str) -> None:
    """Refuse, before anything is read or written, an output that overlaps an input, holds someone else's files,
    or holds a set that may not be replaced."""
    if storage.is_remote(od):
        _remote_listing(str(od), overwrite)
        return
    outdir.check_separate(od, [i.directory for i in ins], flag=flag)
    state = outdir.inspect_output(od)
    outdir.refuse_foreign(od, state)
    if state.kind == "finished" and not overwrite:
        raise SetOpError(f"{od}: already holds a finished set; pass --overwrite to replace it")
    if state.kind == "unfinished" and not overwrite:
        raise SetOpError(f"{od}: holds an unfinished conversion; finish it with the same convert command, or pass "
                         "--overwrite to replace it")


def _write(ins: list[SetInput], od: Path, plan: _RolePlan, work: Path, src: str, options: dict,
           skipped: dict, dropped: dict[str, int], overwrite: bool,
           on_pass: Callable[[str, PassProgress], None] | None) -> dict:
    """Build the set in a staging folder beside ``od`` and move it in once complete: a failure leaves ``od`` as
    it was (an old set stays intact), and only the old set's own files are ever removed."""
    if storage.is_remote(od):
        return _write_remote(ins, str(od), lambda staged: _build(work, plan, staged, src, options, skipped, dropped, on_pass),
                             overwrite)
    staging = outdir.staging_dir(od)
    outdir.check_separate(staging, [i.directory for i in ins])
    created = not od.exists()
    try:
        with OutputLock(od, what="shard"), OutputLock(staging, what="shard"):
            outdir.prepare_staging(staging, keep_unfinished=_same_build(work, plan, staging))
            try:
                with outdir.writing(staging):
                    man = _build(work, plan, staging, src, options, skipped, dropped, on_pass)
            except SetOpError:
                outdir.remove_owned(staging, keep_lock=False)
                _rmdir_quietly(staging)
                raise
            with outdir.writing(od):
                outdir.swap_in(staging, od)
    except BaseException:
        if created:  # leave no empty folder behind where there was none
            outdir.remove_owned(od, keep_lock=False)
            _rmdir_quietly(od)
        raise
    return man


def _same_build(work: Path, plan: _RolePlan, staging: Path) -> bool:
    """True when the staging folder holds shards of an interrupted attempt at this very build (kept: resumed)."""
    try:
        rec = json.loads((work / f"{BUILD_PREFIX}{plan.role}" / PASS_FILE).read_text())
    except (OSError, ValueError):
        return False
    return rec == {"pass": "shard-build", "layout": plan.digest, "into": str(staging)}


def _rmdir_quietly(d: Path) -> None:
    try:
        d.rmdir()
    except OSError:
        pass


def _open_remote_input(d: str) -> SetInput:
    """A set (or a conversion part: unit records, no manifest) at a URL."""
    from ..storage import fs as rfs

    if storage.exists(storage.join(d, mf.MANIFEST_NAME)):
        m = mf.load_manifest(d)
        return SetInput(d, [storage.join(d, s["path"]) for s in m["shards"]], m["source"], m, m["shards"])
    try:
        names = sorted(n for n in rfs.list_objects(d) if n.startswith(f"{UNITS_DIR}/unit-") and n.endswith(".json"))
    except storage.StorageError as e:
        raise SetOpError(str(e)) from e
    if not names:
        raise SetOpError(f"{storage.display(d)}: neither a set (manifest.json) nor a conversion part (units/*.json)")
    shards, source, recorded = [], "", []
    for n in names:
        try:
            rec = parse_json(read_location(storage.join(d, n), max_manifest_bytes(), what="unit record", cached=False),
                             n, max_bytes=max_manifest_bytes())
            part = [s for s in rec["shards"] if isinstance(s, dict)]
        except (ValueError, KeyError, TypeError, storage.StorageError) as e:
            raise SetOpError(f"{storage.display(d)}/{n}: unreadable unit record ({e})") from e
        bad = [s.get("path") for s in part if not mf.safe_relative_path(s.get("path"))]
        if bad:
            raise SetOpError(f"{storage.display(d)}/{n}: unsafe shard path {bad[0]!r}")
        shards += [storage.join(d, s["path"]) for s in part]
        recorded += part
    plan = storage.join(d, ".plan/plan.json")
    if storage.exists(plan):
        try:
            source = str(parse_json(read_location(plan, max_manifest_bytes(), what="plan", cached=False), "plan.json",
                                    max_bytes=max_manifest_bytes())["spec"]["source"])
        except (ValueError, KeyError, TypeError, storage.StorageError) as e:
            raise SetOpError(f"{storage.display(plan)}: unreadable plan ({e})") from e
    return SetInput(d, shards, source, None, recorded)


def _remote_listing(url: str, overwrite: bool) -> dict[str, int]:
    """The objects under an output URL (an interrupted replacement finished first); refuses a read-only scheme,
    a prefix holding someone else's objects, and a set without --overwrite."""
    from ..format import remote_outdir
    from ..storage.urls import READ_ONLY, scheme_of

    try:
        url = storage.check_url(url)
        if scheme_of(url) in READ_ONLY:
            raise SetOpError(f"{storage.display(url)}: {scheme_of(url)}:// locations are read-only")
        remote_outdir.finish_interrupted_swap(url)
        listing = remote_outdir.set_listing(url)
        state = remote_outdir.inspect_output(url, listing)
        outdir.refuse_foreign(storage.display(url), state)  # with or without --overwrite, as a local --out
    except (storage.StorageError, outdir.OutputError) as e:
        raise SetOpError(str(e)) from e
    if state.kind == "finished" and not overwrite:
        raise SetOpError(f"{storage.display(url)} already holds a finished set; pass --overwrite to replace it")
    if state.kind == "unfinished" and not overwrite:
        raise SetOpError(f"{storage.display(url)}: holds an unfinished conversion; finish it with the same convert "
                         "command, or pass --overwrite to replace it")
    return listing


def _write_remote(ins: list[SetInput], url: str, build: Callable[[Path], dict], overwrite: bool) -> dict:
    """Build the set in a local staging folder, then upload shards, index and manifest, in that order (object
    stores have no rename: the manifest, last, is what makes the set exist). A finished set it replaces stays
    readable until the new one is complete beside it (:func:`defm_data.format.remote_outdir.swap_in`)."""
    from ..format import remote_outdir
    from ..storage.upload import staging_dir, upload_in_order

    listing = _remote_listing(url, overwrite)
    staged = staging_dir(url)
    outdir.remove_owned(staged)
    man = build(staged)  # the inputs are read in full first
    order = [[s["path"] for s in man["shards"]], [mf.INDEX_NAME], [mf.MANIFEST_NAME]]
    try:
        if mf.MANIFEST_NAME in listing:
            beside = remote_outdir.staging_url(url)
            remote_outdir.remove_owned_objects(beside)  # what an earlier attempt left there
            upload_in_order(staged, beside, order)
            remote_outdir.swap_in(beside, url)
        else:
            if listing:
                remote_outdir.remove_owned_objects(url, listing)
            upload_in_order(staged, url, order)
    except (storage.StorageError, outdir.OutputError) as e:
        raise SetOpError(str(e)) from e
    outdir.remove_owned(staged)
    return man
