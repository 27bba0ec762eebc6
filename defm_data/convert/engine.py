"""The conversion engine: inputs → work units → shards + unit records → manifest.

* The inputs are planned once (:mod:`.plan`) and cut into work units.
* A unit writes its shards ``<source>-<u:06d>-<j:04d>.tar`` (each under a temporary name, renamed when closed),
  then its index rows ``units/unit-<u>.parquet``, then its record ``units/unit-<u>.json`` (:mod:`.units`); an
  executor (:mod:`.executors`) runs the units that have no record yet.
* When every unit has its record the manifest and index are written (atomically), so an interrupted run, rerun,
  gives byte-identical shards and the same manifest as an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path


from .. import storage
from ..format import outdir
from ..format.outdir import OutputLock
from .converter import ConversionError, Converter
from .dry_run import dry_run as run_dry
from .executors import get_executor
from .limits import pixel_limit
from .plan import PLAN_DIR, ConvertSpec, Plan, converter_for, iter_plan_items, load_input_report, \
    make_plan, parse_part, save_or_check_plan, saved_plan_matches
from .setfiles import write_set_files
from .summary import ConvertSummary, progress_bar
from .units import UNITS_DIR, load_unit_record, reset_converter_cache

__all__ = ["ConvertSpec", "ConvertSummary", "convert", "iter_plan_items", "PLAN_DIR", "UNITS_DIR"]


def convert(spec: ConvertSpec, *, workers: int = 1, part: str | None = None, overwrite: bool = False,
            executor: str = "local", ray_address: str | None = None, progress: bool = True,
            dry_run: bool = False) -> ConvertSummary:
    """Convert ``spec`` into the set at ``spec.out`` (see the module docstring); returns what was done.

    Nothing in ``--out`` is touched before the inputs are planned and the output is known to be safe to write: not
    an input, not inside one, not someone else's folder. ``overwrite`` builds the new set beside the old one and
    swaps it in once complete, so a failed overwrite leaves the old set as it was. An object-store ``--out`` is
    built in a local staging folder and uploaded unit by unit in commit order (:mod:`.remote_out`).
    """
    if storage.is_remote(spec.out):
        from .remote_out import convert_to_url

        return convert_to_url(spec, workers=workers, part=part, overwrite=overwrite, executor=executor,
                              ray_address=ray_address, progress=progress, dry_run=dry_run)
    t0 = time.perf_counter()
    out = Path(spec.out)
    reset_converter_cache()
    part_slice = parse_part(part)
    if spec.max_pixels is not None and spec.max_pixels < 1:
        raise ConversionError(f"--max-pixels must be a positive number of pixels, got {spec.max_pixels}")
    conv = converter_for(spec)
    outdir.check_separate(out, conv.input_paths())
    state = outdir.inspect_output(out)
    outdir.refuse_foreign(out, state)
    if state.kind == "finished" and not overwrite and not dry_run:
        raise ConversionError(f"{out}: already holds a finished set (manifest.json); pass --overwrite to replace it")
    replacing = overwrite and state.kind in ("finished", "unfinished")
    if replacing and part_slice is not None and not dry_run:
        raise ConversionError(f"{out}: --overwrite replaces the whole set and cannot be combined with --part; "
                              "convert the parts into a new --out (or remove the old set first)")
    with pixel_limit(spec.max_pixels):
        plan = make_plan(spec, conv)
        if dry_run:
            return run_dry(plan, conv, t0)
    if not replacing:
        outdir.make_dir(out)
        units = _part_units(plan, part_slice)
        lock = OutputLock(out, units[0], units[-1] + 1 if part_slice else None, what="a second conversion") \
            if units else None
        with lock or contextlib.nullcontext():
            return _run(spec, plan, conv, units, workers, executor, ray_address, progress, t0)
    staging = outdir.staging_dir(out)
    outdir.check_separate(staging, conv.input_paths())
    with OutputLock(out, what="--overwrite"), OutputLock(staging, what="--overwrite"):
        outdir.prepare_staging(staging, keep_unfinished=saved_plan_matches(staging, plan))
        staged = dataclasses.replace(spec, out=str(staging))
        summary = _run(staged, plan, conv, list(range(plan.num_units)), workers, executor, ray_address, progress, t0)
        if summary.finished:
            with outdir.writing(out):
                outdir.swap_in(staging, out)
            summary.out = out
    return summary


def _part_units(plan: Plan, part: tuple[int, int] | None) -> list[int]:
    units = list(range(plan.num_units))
    if part is None:
        return units
    i, n = part
    return units[i * len(units) // n:(i + 1) * len(units) // n]


def _run(spec: ConvertSpec, plan: Plan, conv: Converter, units: list[int], workers: int, executor: str,
         ray_address: str | None, progress: bool, t0: float) -> ConvertSummary:
    """Run the unfinished units of ``units`` into ``spec.out``, finalize the set if every unit is done."""
    out = Path(spec.out)
    with outdir.writing(out):
        save_or_check_plan(out, plan)
    done = {u: r for u in units if (r := load_unit_record(out, u)) is not None}
    todo = [u for u in units if u not in done]
    summary = ConvertSummary(out=out, units_total=plan.num_units, units_done_before=len(done))
    bar = progress_bar(total=sum(plan.unit_size(u) for u in units), initial=sum(plan.unit_size(u) for u in done),
                    enabled=progress, desc=f"convert {spec.source}")
    counted = {"samples": 0}

    def on_done(rec: dict) -> None:
        summary.units_run += 1
        n = sum(s["num_samples"] for s in rec["shards"])
        counted["samples"] += n
        bar.update(rec["num_items"])
        el = time.perf_counter() - t0
        bar.set_postfix(samples=counted["samples"], rate=f"{counted['samples'] / max(el, 1e-9):.1f}/s")

    run_units = get_executor(executor, workers=workers, address=ray_address)
    try:
        run_units(spec, plan, todo, on_done)
    finally:
        bar.close()
    with outdir.writing(out):
        summary.finished = _finalize_if_complete(out, plan, spec, conv)
    summary.skipped, summary.ignored = load_input_report(out)
    for u in units:
        if (rec := load_unit_record(out, u)) is not None:
            summary.add_unit(rec)
    summary.seconds = time.perf_counter() - t0
    return summary


def _finalize_if_complete(out: Path, plan: Plan, spec: ConvertSpec, conv: Converter) -> bool:
    records = []
    for u in range(plan.num_units):
        rec = load_unit_record(out, u)
        if rec is None:
            return False
        records.append(rec)
    with outdir.finalizing(out):
        if outdir.inspect_output(out).kind != "finished":  # else another --part wrote them while this one ran
            write_set_files(out, plan, spec, conv, records)
    return True


