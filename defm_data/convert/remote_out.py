"""``convert --out s3://…`` (or gs://, az://): the engine's units built in a local staging folder, uploaded in
commit order.

The remote prefix is the authority on what is done; the staging folder (``$DEFM_STAGING``, see
:func:`defm_data.storage.upload.staging_dir`) only holds work in progress:

1. The plan (``.plan/``) is uploaded before any unit; a run with other inputs or options meets the remote plan
   and is refused, exactly as on a shared disk.
2. A unit is committed remotely once its record ``units/unit-<u>.json`` is there; it is uploaded only after the
   unit's shards and index rows, so a record never names a missing shard. A unit finished locally but not
   uploaded (``kill -9`` mid-upload) is uploaded from staging; every other unit without a remote record is run
   again, giving the same bytes. Uploaded shards are removed from staging, so its disk use stays at a few units.
3. When every unit of the plan has its remote record (``--part i/N`` from several machines: whichever finishes
   last), the index is built from the units' index rows and uploaded, then the manifest, last.

Objects only appear under their final names complete (single PUT or a completed multipart upload), so no
object under a final name is ever partial.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from .. import storage
from ..format import manifest as mf
from ..format import outdir, remote_outdir
from ..format.outdir import OutputLock
from ..storage import fs as rfs
from ..storage.upload import staging_dir, upload_group, upload_in_order
from ..storage.urls import READ_ONLY, scheme_of
from .converter import ConversionError
from .dry_run import dry_run as dry_run_units
from .executors import get_executor
from .limits import pixel_limit
from .plan import (INPUTS_FILE, PLAN_DIR, ConvertSpec, converter_for, make_plan, parse_part, plan_record_matches,
                   save_or_check_plan, saved_plan_matches)
from .setfiles import write_set_files
from .summary import ConvertSummary, progress_bar
from .units import UNITS_DIR, load_unit_record, reset_converter_cache, unit_name

log = logging.getLogger(__name__)

PLAN_MARKER = f"{PLAN_DIR}/plan.json"
PLAN_FILES = (f"{PLAN_DIR}/items.txt", f"{PLAN_DIR}/{INPUTS_FILE}", PLAN_MARKER)  # the marker last


def _record_name(u: int) -> str:
    return f"{UNITS_DIR}/{unit_name(u)}.json"


def _rows_name(u: int) -> str:
    return f"{UNITS_DIR}/{unit_name(u)}.parquet"


def _target(spec: ConvertSpec) -> str:
    try:
        url = storage.check_url(spec.out)
    except storage.StorageError as e:
        raise ConversionError(str(e)) from e
    if scheme_of(url) in READ_ONLY:
        raise ConversionError(f"{storage.display(url)}: {scheme_of(url)}:// locations are read-only; convert to a "
                              "local folder or an object store (s3://, gs://, az://)")
    return url


def _fetch_records(url: str, units: list[int], listing: dict[str, int]) -> dict[int, dict[str, Any]]:
    """The remote records of ``units`` whose shards and index rows are all there with the recorded sizes."""
    candidates = [u for u in units if _record_name(u) in listing and _rows_name(u) in listing]

    def get(u: int) -> tuple[int, dict | None]:
        rec = remote_outdir.read_record(str(storage.join(url, _record_name(u))), listing[_record_name(u)])
        shards = rec.get("shards") if isinstance(rec, dict) else None
        if not isinstance(shards, list):
            return u, None
        ok = all(isinstance(s, dict) and listing.get(s.get("path")) == s.get("bytes") for s in shards)
        return u, rec if ok else None

    with ThreadPoolExecutor(max_workers=16) as pool:
        return {u: r for u, r in pool.map(get, candidates) if r is not None}


def _upload_unit(staging: Path, url: str, rec: dict[str, Any]) -> None:
    u = int(rec["unit"])
    upload_in_order(staging, url, [[s["path"] for s in rec["shards"]] + [_rows_name(u)], [_record_name(u)]])
    for s in rec["shards"]:  # committed remotely: the staged copy is no longer needed
        (staging / s["path"]).unlink(missing_ok=True)


def convert_to_url(spec: ConvertSpec, *, workers: int = 1, part: str | None = None, overwrite: bool = False,
                   executor: str = "local", ray_address: str | None = None, progress: bool = True,
                   dry_run: bool = False):
    t0 = time.perf_counter()
    url = _target(spec)
    try:
        swapped = not dry_run and remote_outdir.finish_interrupted_swap(url)
        listing = remote_outdir.set_listing(url)
        state = remote_outdir.inspect_output(url, listing)
        outdir.refuse_foreign(storage.display(url), state)  # as a local --out: someone else's objects stay theirs
    except (storage.StorageError, outdir.OutputError) as e:
        raise ConversionError(str(e)) from e
    if swapped:
        log.warning("%s: finished replacing the set there by the one an earlier --overwrite built",
                    storage.display(url))
    if state.kind == "finished" and not overwrite and not dry_run:
        raise ConversionError(f"{storage.display(url)} already holds a finished set (manifest.json); pass "
                              "--overwrite to replace it")
    if spec.max_pixels is not None and spec.max_pixels < 1:
        raise ConversionError(f"--max-pixels must be a positive number of pixels, got {spec.max_pixels}")
    p = parse_part(part)
    replacing = overwrite and state.kind == "finished"
    if replacing and p is not None and not dry_run:
        raise ConversionError(f"{storage.display(url)}: --overwrite replaces the whole set and cannot be combined "
                              "with --part; convert the parts into a new prefix (or remove the old set first)")
    reset_converter_cache()
    lspec = dataclasses.replace(spec, out=str(staging_dir(url)))
    conv = converter_for(lspec)
    with pixel_limit(spec.max_pixels):
        plan = make_plan(lspec, conv)
        if dry_run:
            summary = dry_run_units(plan, conv, t0)
            summary.out = url  # type: ignore[assignment]
            return summary
    if replacing and swapped and PLAN_MARKER in listing and \
            plan_record_matches(rfs.read_bytes(str(storage.join(url, PLAN_MARKER))), plan):
        replacing = overwrite = False  # the swap just finished was this replacement's: nothing is left to convert
    if not replacing:
        return _convert_into(spec, url, conv, plan, p, listing, overwrite, workers, executor, ray_address,
                             progress, t0)
    # the new set is built complete beside the old one, which stays readable, then swapped in
    staged = remote_outdir.staging_url(url)
    staged_listing = rfs.list_objects(staged)
    plan_raw = rfs.read_bytes(str(storage.join(staged, PLAN_MARKER))) if PLAN_MARKER in staged_listing else None
    fresh = plan_raw is None or not plan_record_matches(plan_raw, plan)  # else a replacement of these inputs resumes
    summary = _convert_into(dataclasses.replace(spec, out=staged), staged, conv, plan, None, staged_listing, fresh,
                            workers, executor, ray_address, progress, t0)
    if summary.finished:
        try:
            remote_outdir.swap_in(staged, url)
        except outdir.OutputError as e:  # refused before anything was touched
            raise ConversionError(str(e)) from e
        except storage.StorageError as e:
            raise ConversionError(f"{e} (the new set is complete in {storage.display(staged)}: rerun the command "
                                  "to finish replacing the old one)") from e
        summary.out = url  # type: ignore[assignment]
    return summary


def _convert_into(spec: ConvertSpec, url: str, conv, plan, p: tuple[int, int] | None, listing: dict[str, int],
                  overwrite: bool, workers: int, executor: str, ray_address: str | None, progress: bool, t0: float):
    """Run this process's units of ``plan`` into ``url`` (built in its local staging folder); ``overwrite``
    removes what this tool wrote there first."""
    staging = staging_dir(url)
    lspec = dataclasses.replace(spec, out=str(staging))
    units = list(range(plan.num_units))
    if p is not None:
        i, n = p
        units = units[i * len(units) // n:(i + 1) * len(units) // n]
    # processes of this machine converting to one URL share the staging folder: the same lock as a local --out
    lock = OutputLock(staging, units[0], units[-1] + 1 if p else None, what="a second conversion") if units else None
    with lock or contextlib.nullcontext():
        return _convert_units(spec, url, staging, lspec, conv, plan, units, listing, overwrite, workers, executor,
                              ray_address, progress, t0)


def _convert_units(spec: ConvertSpec, url: str, staging: Path, lspec: ConvertSpec, conv, plan, units: list[int],
                   listing: dict[str, int], overwrite: bool, workers: int, executor: str, ray_address: str | None,
                   progress: bool, t0: float):
    if overwrite or PLAN_MARKER not in listing or not saved_plan_matches(staging, plan):
        outdir.remove_owned(staging)  # nothing remote to continue, or leftovers of other inputs: stale
    if overwrite and listing:
        remote_outdir.remove_owned_objects(url, listing)
        listing = remote_outdir.set_listing(url)
    if PLAN_MARKER in listing:  # the remote plan decides: a different one is refused by save_or_check_plan
        (staging / PLAN_DIR).mkdir(parents=True, exist_ok=True)
        for name in PLAN_FILES:
            if name in listing:
                (staging / name).write_bytes(rfs.read_bytes(str(storage.join(url, name))))
        save_or_check_plan(staging, plan)
    else:
        save_or_check_plan(staging, plan)
        upload_in_order(staging, url, [list(PLAN_FILES[:-1]), [PLAN_MARKER]])
    done = _fetch_records(url, units, listing)
    for rec in done.values():  # committed remotely; a kill before the staged copies were removed leaves them
        for sh in rec["shards"]:
            (staging / sh["path"]).unlink(missing_ok=True)
    for u in units:  # finished in staging, never (or not fully) uploaded: upload, do not recompute
        if u not in done and (rec := load_unit_record(staging, u)) is not None:
            _upload_unit(staging, url, rec)
            done[u] = rec
    todo = [u for u in units if u not in done]
    summary = ConvertSummary(out=url, units_total=plan.num_units, units_done_before=len(done))  # type: ignore[arg-type]
    bar = progress_bar(total=sum(len(plan.unit_items(u)) for u in units),
                    initial=sum(len(plan.unit_items(u)) for u in done), enabled=progress,
                    desc=f"convert {spec.source} → {storage.display(url)}")
    records: dict[int, dict] = dict(done)

    def on_done(rec: dict) -> None:
        _upload_unit(staging, url, rec)
        records[int(rec["unit"])] = rec
        summary.units_run += 1
        bar.update(rec["num_items"])

    try:
        get_executor(executor, workers=workers, address=ray_address)(lspec, plan, todo, on_done)
    finally:
        bar.close()
    summary.finished = _finalize_if_complete(url, staging, plan, lspec, conv, write_set_files)
    for u in units:
        if u in records:
            summary.add_unit(records[u])
    summary.seconds = time.perf_counter() - t0
    return summary


def _finalize_if_complete(url: str, staging: Path, plan, spec: ConvertSpec, conv, write_set_files) -> bool:
    """Index, then manifest, once every unit of the plan (all parts) has its remote record."""
    listing = rfs.list_objects(url)
    all_units = list(range(plan.num_units))
    records = _fetch_records(url, all_units, listing)
    if len(records) != len(all_units):
        return False
    (staging / UNITS_DIR).mkdir(exist_ok=True)
    for u in all_units:  # other parts' index rows
        local = staging / _rows_name(u)
        if not local.exists() or local.stat().st_size != listing[_rows_name(u)]:
            local.write_bytes(rfs.read_bytes(str(storage.join(url, _rows_name(u)))))
    write_set_files(staging, plan, spec, conv, [records[u] for u in all_units])
    upload_group(staging, url, [mf.INDEX_NAME])
    upload_group(staging, url, [mf.MANIFEST_NAME])
    return True
