"""The conversion engine: inputs → work units → shards + unit records → manifest.

* The inputs are planned once (:mod:`.plan`) and cut into work units.
* A unit writes its shards ``<source>-<u:06d>-<j:04d>.tar`` (each under a temporary name, renamed when closed),
  then its index rows ``units/unit-<u>.parquet``, then its record ``units/unit-<u>.json`` (:mod:`.units`); an
  executor (:mod:`.executors`) runs the units that have no record yet.
* When every unit has its record the manifest and index are written (atomically), so an interrupted run, rerun,
  gives byte-identical shards and the same manifest as an uninterrupted one.
"""
from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ..format import manifest as mf
from .. import storage
from .converter import ConversionError, Converter
from .executors import get_executor
from .plan import PLAN_DIR, ConvertSpec, Plan, converter_for, curation_for, iter_plan_items, make_plan, parse_part, \
    save_or_check_plan
from .units import UNITS_DIR, curated_samples, load_unit_record, reset_converter_cache, unit_name

__all__ = ["ConvertSpec", "ConvertSummary", "convert", "iter_plan_items", "PLAN_DIR", "UNITS_DIR"]


@dataclass
class ConvertSummary:
    out: Path
    num_samples: int = 0
    total_bytes: int = 0
    skipped: dict[str, dict] = field(default_factory=dict)
    curation: dict[str, Any] = field(default_factory=dict)
    units_total: int = 0
    units_done_before: int = 0
    units_run: int = 0
    seconds: float = 0.0
    finished: bool = False
    dry_run: bool = False

    def add_unit(self, rec: dict) -> None:
        """Count one committed unit's record into the totals."""
        self.num_samples += sum(s["num_samples"] for s in rec["shards"])
        self.total_bytes += sum(s["bytes"] for s in rec["shards"])
        mf.merge_skips(self.skipped, rec["skipped"])
        mf.merge_curation(self.curation, rec["curation"])

    @property
    def num_skipped(self) -> int:
        return sum(v["count"] for v in self.skipped.values())

    def lines(self) -> list[str]:
        rate = self.num_samples / self.seconds if self.seconds > 0 else 0.0
        if self.dry_run:
            out = [f"dry run for {self.out} (nothing written): {self.num_samples} samples would be kept, "
                   f"{self.num_skipped} inputs skipped; {self.seconds:.1f} s"]
            out += [f"skipped {r}: {v['count']}  e.g. {v['examples'][0] if v['examples'] else ''}"
                    for r, v in sorted(self.skipped.items())]
            return out + [f"curation would drop {r}: {n}" for r, n in sorted(self.curation.get("dropped", {}).items())]
        out = [f"set: {self.out}" + ("" if self.finished else "  (unfinished: run the remaining parts)"),
               f"converted: {self.num_samples} samples, {self.total_bytes / 1e6:.1f} MB in {self.seconds:.1f} s"
               f" ({rate:.1f} samples/s); units {self.units_run} run, {self.units_done_before} already done,"
               f" {self.units_total} total"]
        for reason, v in sorted(self.skipped.items()):
            out.append(f"skipped {reason}: {v['count']}  e.g. {v['examples'][0] if v['examples'] else ''}")
        for reason, n in sorted(self.curation.get("dropped", {}).items()):
            out.append(f"curation dropped {reason}: {n}")
        return out


def clear_set(out: Path) -> None:
    """Remove what a conversion writes (only our files; anything else in the folder is left alone)."""
    for name in (mf.MANIFEST_NAME, mf.INDEX_NAME):
        (out / name).unlink(missing_ok=True)
    for d in (PLAN_DIR, UNITS_DIR):
        shutil.rmtree(out / d, ignore_errors=True)
    for p in list(out.glob("*.tar")) + list(out.glob(".*.tmp")):
        p.unlink()


def convert(spec: ConvertSpec, *, workers: int = 1, part: str | None = None, overwrite: bool = False,
            executor: str = "local", ray_address: str | None = None, progress: bool = True,
            dry_run: bool = False) -> ConvertSummary:
    if storage.is_remote(spec.out):  # built in a local staging folder, uploaded unit by unit in commit order
        from .remote_out import convert_to_url

        return convert_to_url(spec, workers=workers, part=part, overwrite=overwrite, executor=executor,
                              ray_address=ray_address, progress=progress, dry_run=dry_run)
    t0 = time.perf_counter()
    out = Path(spec.out)
    reset_converter_cache()
    if (out / mf.MANIFEST_NAME).exists():
        if not overwrite:
            raise ConversionError(f"{out} already holds a finished set (manifest.json); pass --overwrite to replace it")
        clear_set(out)
    elif overwrite and out.exists():
        clear_set(out)
    conv = converter_for(spec)
    plan = make_plan(spec, conv)
    if dry_run:
        return _dry_run(plan, conv, t0)
    out.mkdir(parents=True, exist_ok=True)
    save_or_check_plan(out, plan)
    units = list(range(plan.num_units))
    p = parse_part(part)
    if p is not None:
        i, n = p
        units = units[i * len(units) // n:(i + 1) * len(units) // n]
    done = {u: r for u in units if (r := load_unit_record(out, u)) is not None}
    todo = [u for u in units if u not in done]
    summary = ConvertSummary(out=out, units_total=plan.num_units, units_done_before=len(done))
    bar = _progress(total=sum(len(plan.unit_items(u)) for u in units), initial=sum(len(plan.unit_items(u)) for u in done),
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
    summary.finished = _finalize_if_complete(out, plan, spec, conv)
    for u in units:
        rec = load_unit_record(out, u)
        if rec is not None:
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
    write_set_files(out, plan, spec, conv, records)
    return True


def write_set_files(out: Path, plan: Plan, spec: ConvertSpec, conv: Converter, records: list[dict]) -> None:
    """The set's index (from the units' index rows in ``out/units``) and then its manifest, atomically."""
    shards: list[dict] = []
    skipped: dict = {}
    curation: dict = {"kept": 0, "dropped": {"target_count": plan.dropped_by_target} if plan.dropped_by_target else {}}
    tables = []
    for u, rec in enumerate(records):
        shards.extend(rec["shards"])
        mf.merge_skips(skipped, rec["skipped"])
        mf.merge_curation(curation, rec["curation"])
        tables.append(pq.read_table(out / UNITS_DIR / f"{unit_name(u)}.parquet"))
    index = pa.concat_tables(tables) if tables else mf.INDEX_SCHEMA.empty_table()
    tmp = out / f".{mf.INDEX_NAME}.tmp"
    pq.write_table(index, tmp)
    os.replace(tmp, out / mf.INDEX_NAME)
    man = mf.new_manifest(source=spec.source, options=spec.options,
                          curation_options=curation_for(type(conv), spec.curation).to_json(),
                          shards=shards, skipped=skipped, curation=curation,
                          extra={"input": spec.root, "converter_kind": conv.kind, "num_inputs": len(plan.items),
                                 "storage": {"float": spec.float_storage, "zstd_level": spec.zstd_level}})
    mf.atomic_write_json(out / mf.MANIFEST_NAME, man)


def _dry_run(plan: Plan, conv: Converter, t0: float) -> ConvertSummary:
    """Decode and curate every input without writing anything; report what would be kept."""
    summary = ConvertSummary(out=Path(plan.spec.out), units_total=plan.num_units)
    dropped: dict[str, int] = {}
    for u in range(plan.num_units):
        # zstd level 1: the bytes are thrown away, and curation judges the decoded depth, which the level does not change
        for _ in curated_samples(plan.spec, conv, plan.unit_items(u), plan.unit_offsets(u), summary.skipped, dropped,
                                 level=1):
            summary.num_samples += 1
    if plan.dropped_by_target:
        dropped["target_count"] = plan.dropped_by_target
    summary.curation = {"kept": summary.num_samples, "dropped": dropped}
    summary.dry_run = True
    summary.seconds = time.perf_counter() - t0
    return summary


class _NoBar:
    def update(self, n: int = 1) -> None: ...
    def set_postfix(self, **kw: Any) -> None: ...
    def close(self) -> None: ...


def _progress(*, total: int, initial: int, enabled: bool, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="input", dynamic_ncols=True)


