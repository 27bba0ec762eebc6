"""The conversion engine: inputs → work units → shards + unit records → manifest.

* The converter's inputs are enumerated once, sorted, and frozen in ``.plan/`` (so a resume, a worker, a Ray task
  or another ``--part`` sees exactly the same list). Unit ``u`` is ``items[u*K:(u+1)*K]``.
* A unit writes its shards ``<source>-<u:06d>-<j:04d>.tar`` (each under a temporary name, renamed when closed),
  then its index rows ``units/unit-<u>.parquet``, then its record ``units/unit-<u>.json``. The record is the
  commit marker: a unit without one is redone from scratch, after its stray shards are removed.
* When every unit has its record the manifest and index are written (atomically), so an interrupted run, rerun,
  gives byte-identical shards and the same manifest as an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import pyarrow.parquet as pq

from ..format import manifest as mf
from .converter import ConversionError, Converter, SkipInput, Skipped, get_converter
from .curation import CurationOptions, Curator, sequence_offsets
from ..format.keys import make_key
from ..format.record import encode_sample_with_depth
from ..format.sample import DepthSample
from ..format.shards import DEFAULT_MAX_BYTES, DEFAULT_MAX_COUNT, ShardSink

PLAN_DIR = ".plan"
UNITS_DIR = "units"


@dataclass
class ConvertSpec:
    """Everything a worker needs to convert one unit; plain data, so it pickles to processes and Ray."""

    source: str
    root: str | None
    out: str
    options: dict[str, Any] = field(default_factory=dict)
    curation: dict[str, Any] = field(default_factory=dict)
    samples_per_shard: int = DEFAULT_MAX_COUNT
    max_shard_bytes: int = DEFAULT_MAX_BYTES
    float_storage: str = "f16"
    zstd_level: int = 12
    items_per_unit: int | None = None
    #: keep exactly this many inputs, chosen by a seeded hash of their names (before anything is decoded)
    target_count: int | None = None
    target_seed: int = 0

    def fingerprint(self) -> dict[str, Any]:
        """What must match for a rerun to continue an unfinished conversion."""
        d = dataclasses.asdict(self)
        d.pop("out")
        d["root"] = str(Path(self.root).resolve()) if self.root else None
        return d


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


# ---------------------------------------------------------------------------------------------------------
# planning

def _converter_for(spec: ConvertSpec) -> Converter:
    cls = get_converter(spec.source)
    opts = cls.Options.from_json(spec.options)
    return cls(Path(spec.root) if spec.root else None, opts)


def curation_for(cls: type[Converter], overrides: dict[str, Any]) -> CurationOptions:
    return CurationOptions.from_json({**cls.curation_defaults, **overrides})


@dataclass
class Plan:
    spec: ConvertSpec
    items: list[str]
    items_per_unit: int
    dropped_by_target: int = 0
    #: per unit, frames of each sequence in earlier units (so --stride ignores unit boundaries)
    seq_offsets: list[dict[str, int]] = field(default_factory=list)

    def unit_offsets(self, u: int) -> dict[str, int]:
        return self.seq_offsets[u] if self.seq_offsets else {}

    @property
    def num_units(self) -> int:
        return max(1, -(-len(self.items) // self.items_per_unit)) if self.items else 0

    def unit_items(self, u: int) -> list[str]:
        return self.items[u * self.items_per_unit:(u + 1) * self.items_per_unit]


def make_plan(spec: ConvertSpec, conv: Converter) -> Plan:
    items = list(conv.items())
    if items != sorted(items) and not getattr(conv, "ordered_items", False):
        items = sorted(items)
    for it in items:
        if "\n" in it:
            raise ConversionError(f"{spec.source}: input name with a newline: {it!r}")
    if len(set(items)) != len(items):
        raise ConversionError(f"{spec.source}: duplicate inputs in enumeration")
    dropped = 0
    if spec.target_count is not None and spec.target_count < len(items):
        if spec.target_count < 0:
            raise ConversionError("--target-count must be >= 0")
        ranked = sorted(items, key=lambda it: (_hash_item(it, spec.target_seed), it))
        keep = set(ranked[:spec.target_count])
        dropped = len(items) - len(keep)
        items = [it for it in items if it in keep]
    k = max(1, int(spec.items_per_unit or conv.items_per_unit or spec.samples_per_shard))
    plan = Plan(spec, items, k, dropped_by_target=dropped)
    plan.seq_offsets = sequence_offsets([plan.unit_items(u) for u in range(plan.num_units)], conv.sequence_of)
    return plan


def _hash_item(item: str, seed: int) -> int:
    return int.from_bytes(hashlib.blake2b(f"{seed}:{item}".encode(), digest_size=8).digest(), "little")


def _plan_paths(out: Path) -> tuple[Path, Path]:
    return out / PLAN_DIR / "plan.json", out / PLAN_DIR / "items.txt"


def save_or_check_plan(out: Path, plan: Plan) -> None:
    pj, pi = _plan_paths(out)
    body = "\n".join(plan.items).encode()
    digest = hashlib.sha256(body).hexdigest()
    record = {"spec": plan.spec.fingerprint(), "num_items": len(plan.items), "items_sha256": digest,
              "items_per_unit": plan.items_per_unit, "num_units": plan.num_units}
    if pj.exists():
        old = json.loads(pj.read_text())
        if old != record:
            diff = sorted(k for k in set(old) | set(record) if old.get(k) != record.get(k))
            raise ConversionError(
                f"{out} holds an unfinished conversion with different inputs or options ({', '.join(diff)} differ); "
                "rerun with the same arguments to finish it, or pass --overwrite to start again")
        return
    pj.parent.mkdir(parents=True, exist_ok=True)
    mf.atomic_write_bytes(pi, body)
    mf.atomic_write_json(pj, record)


# ---------------------------------------------------------------------------------------------------------
# one unit

_CONVERTER_CACHE: dict[str, Converter] = {}


def _cached_converter(spec: ConvertSpec) -> Converter:
    key = json.dumps(spec.fingerprint(), sort_keys=True)
    if key not in _CONVERTER_CACHE:
        _CONVERTER_CACHE.clear()
        _CONVERTER_CACHE[key] = _converter_for(spec)
    return _CONVERTER_CACHE[key]


def unit_name(u: int) -> str:
    return f"unit-{u:06d}"


def _add_skip(skipped: dict, reason: str, example: str) -> None:
    slot = skipped.setdefault(reason, {"count": 0, "examples": []})
    slot["count"] += 1
    if len(slot["examples"]) < mf.MAX_EXAMPLES:
        slot["examples"].append(example)


def run_unit(spec: ConvertSpec, u: int, items: list[str], seq_offsets: dict[str, int] | None = None) -> dict[str, Any]:
    """Convert one unit and commit it; returns its record. Safe to call again after a crash."""
    out = Path(spec.out)
    conv = _cached_converter(spec)
    curator = Curator(curation_for(type(conv), spec.curation), seq_offsets)
    prefix = f"{spec.source}-{u:06d}"
    _remove_unit_leftovers(out, prefix)
    sink = ShardSink(out, prefix, max_count=spec.samples_per_shard, max_bytes=spec.max_shard_bytes)
    skipped: dict[str, dict] = {}
    dropped: dict[str, int] = {}
    kept = 0
    seen_keys: set[str] = set()
    try:
        for item, samples in conv.read_unit(items):
            for sample in _guard(item, samples, skipped):
                key = make_key(spec.source, sample.origin)
                if key in seen_keys:
                    _add_skip(skipped, "duplicate_origin", f"{item}: origin {sample.origin} appears twice")
                    continue
                seen_keys.add(key)
                try:
                    # depth_m is what readers will decode (float16 rounding and all): curation judges that
                    members, rec, depth_m = encode_sample_with_depth(
                        sample, source=spec.source, key=key, float_storage=spec.float_storage, level=spec.zstd_level)
                except ValueError as e:
                    _add_skip(skipped, "invalid_sample", f"{item}: {e}")
                    continue
                reason = curator.decide(key, conv.sequence_of_sample(item, sample), depth_m, rec)
                if reason is not None:
                    dropped[reason] = dropped.get(reason, 0) + 1
                    continue
                kept += 1
                sink.add(key, members, _index_row(rec))
        shards, rows = sink.close()
    except BaseException:
        sink.abort()
        raise
    units = out / UNITS_DIR
    units.mkdir(exist_ok=True)
    mf.write_index(units / f"{unit_name(u)}.parquet", rows)
    record = {"unit": u, "num_items": len(items), "shards": [s.to_json() for s in shards], "skipped": skipped,
              "curation": {"kept": kept, "dropped": dropped}}
    mf.atomic_write_json(units / f"{unit_name(u)}.json", record)
    return record


#: errors a converter's read may raise for one bad input; anything else (a bug, a full disk) stops the run
INPUT_ERRORS = (OSError, ValueError, KeyError, IndexError, TypeError, RuntimeError, EOFError, SkipInput)


def _guard(item: str, samples: Iterable[DepthSample | Skipped], skipped: dict) -> Iterator[DepthSample]:
    """The samples of one input; a failure skips the rest of that input and is recorded with its reason.

    Samples already yielded by a multi-frame input (a bag, a .sens stream) before the failure are kept, and
    ``Skipped`` markers it yields are counted without stopping it.
    """
    it = iter(samples)
    while True:
        try:
            sample = next(it)
        except StopIteration:
            return
        except SkipInput as e:
            _add_skip(skipped, e.reason, f"{item}: {e.detail or e.reason}")
            return
        except INPUT_ERRORS as e:
            _add_skip(skipped, f"error_{type(e).__name__}", f"{item}: {e}")
            return
        if isinstance(sample, Skipped):
            _add_skip(skipped, sample.reason, f"{item}: {sample.detail or sample.reason}")
            continue
        yield sample


def _index_row(rec: dict[str, Any]) -> dict[str, Any]:
    label = rec.get("labels", {}).get("class")
    return {"width": rec["width"], "height": rec["height"], "valid_fraction": rec["valid_fraction"],
            "depth_min": rec["depth_min"], "depth_median": rec["depth_median"], "depth_max": rec["depth_max"],
            "origin": json.dumps(rec["origin"], sort_keys=True), "split": rec["split"],
            "label": int(label) if isinstance(label, int) else None}


def _remove_unit_leftovers(out: Path, prefix: str) -> None:
    for p in out.glob(f"{prefix}-*.tar"):
        p.unlink()
    for p in out.glob(f".{prefix}-*.tar.tmp"):
        p.unlink()


def load_unit_record(out: Path, u: int) -> dict[str, Any] | None:
    """The unit's record if the unit is complete on disk (record present, every shard with its size)."""
    p = out / UNITS_DIR / f"{unit_name(u)}.json"
    if not p.exists():
        return None
    try:
        rec = json.loads(p.read_text())
    except json.JSONDecodeError:
        return None
    for s in rec["shards"]:
        sp = out / s["path"]
        if not sp.exists() or sp.stat().st_size != s["bytes"]:
            return None
    if not (out / UNITS_DIR / f"{unit_name(u)}.parquet").exists():
        return None
    return rec


# ---------------------------------------------------------------------------------------------------------
# the whole conversion

def parse_part(part: str | None) -> tuple[int, int] | None:
    if part is None:
        return None
    try:
        i, n = (int(x) for x in part.split("/"))
    except ValueError:
        raise ConversionError(f"--part must look like i/N (e.g. 0/4), got {part!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ConversionError(f"--part {part}: need 0 <= i < N")
    return i, n


def _clear_set(out: Path) -> None:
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
    t0 = time.perf_counter()
    out = Path(spec.out)
    _CONVERTER_CACHE.clear()  # a fresh converter per conversion: side files may have changed since the last one
    if (out / mf.MANIFEST_NAME).exists():
        if not overwrite:
            raise ConversionError(f"{out} already holds a finished set (manifest.json); pass --overwrite to replace it")
        _clear_set(out)
    elif overwrite and out.exists():
        _clear_set(out)
    conv = _converter_for(spec)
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

    try:
        if executor == "ray":
            from .ray_executor import run_units_ray

            run_units_ray(spec, plan, todo, on_done, address=ray_address)
        elif executor == "local":
            _run_units_local(spec, plan, todo, workers, on_done)
        else:
            raise ConversionError(f"unknown executor {executor!r}; expected local or ray")
    finally:
        bar.close()
    summary.finished = _finalize_if_complete(out, plan, spec, conv)
    for u in units:
        rec = load_unit_record(out, u)
        if rec is None:
            continue
        summary.num_samples += sum(s["num_samples"] for s in rec["shards"])
        summary.total_bytes += sum(s["bytes"] for s in rec["shards"])
        mf.merge_skips(summary.skipped, rec["skipped"])
        mf.merge_curation(summary.curation, rec["curation"])
    summary.seconds = time.perf_counter() - t0
    return summary


def _run_units_local(spec: ConvertSpec, plan: Plan, todo: list[int], workers: int, on_done: Callable[[dict], None]) -> None:
    if workers <= 1 or len(todo) <= 1:
        for u in todo:
            on_done(run_unit(spec, u, plan.unit_items(u), plan.unit_offsets(u)))
        return
    # spawn: workers start clean (no forked locks or torch threads) and import only what a unit needs
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        pending = {pool.submit(run_unit, spec, u, plan.unit_items(u), plan.unit_offsets(u)) for u in todo}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                on_done(f.result())


def _finalize_if_complete(out: Path, plan: Plan, spec: ConvertSpec, conv: Converter) -> bool:
    records = []
    for u in range(plan.num_units):
        rec = load_unit_record(out, u)
        if rec is None:
            return False
        records.append(rec)
    shards: list[dict] = []
    skipped: dict = {}
    curation: dict = {"kept": 0, "dropped": {"target_count": plan.dropped_by_target} if plan.dropped_by_target else {}}
    tables = []
    for u, rec in enumerate(records):
        shards.extend(rec["shards"])
        mf.merge_skips(skipped, rec["skipped"])
        mf.merge_curation(curation, rec["curation"])
        tables.append(pq.read_table(out / UNITS_DIR / f"{unit_name(u)}.parquet"))
    import pyarrow as pa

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
    return True


def _dry_run(plan: Plan, conv: Converter, t0: float) -> ConvertSummary:
    """Decode and curate every input without writing anything; report what would be kept."""
    summary = ConvertSummary(out=Path(plan.spec.out), units_total=plan.num_units)
    dropped: dict[str, int] = {}
    for u in range(plan.num_units):
        curator = Curator(curation_for(type(conv), plan.spec.curation), plan.unit_offsets(u))  # as a real run
        for item, samples in conv.read_unit(plan.unit_items(u)):
            for sample in _guard(item, samples, summary.skipped):
                key = make_key(plan.spec.source, sample.origin)
                try:
                    _, rec, d = encode_sample_with_depth(sample, source=plan.spec.source, key=key,
                                                         float_storage=plan.spec.float_storage, level=1)
                except ValueError as e:
                    _add_skip(summary.skipped, "invalid_sample", f"{item}: {e}")
                    continue
                reason = curator.decide(key, conv.sequence_of_sample(item, sample), d, rec)
                if reason:
                    dropped[reason] = dropped.get(reason, 0) + 1
                else:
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


def iter_plan_items(out: Path) -> Iterable[str]:
    _, pi = _plan_paths(out)
    return pi.read_text().split("\n") if pi.exists() else []
