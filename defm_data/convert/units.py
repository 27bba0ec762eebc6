"""One work unit: convert its inputs, write its shards, then its index rows, then its record.

The record (``units/unit-<u>.json``) is the commit marker: a unit without one is redone from scratch, after its
stray shards are removed, so every unit is safe to run again after a crash.

A unit's samples go through two steps: :func:`prepare_samples` (read, encode, screen by curation: depends on the
sample alone) and :func:`decide_samples` (repeated keys, stride, near-duplicates: depends on the unit's earlier
samples, so it runs once, in input order). Between them the samples may travel: several processes can prepare
fragments of one unit (:mod:`.fragments`) and the decisions are the ones a single process makes.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ..format import manifest as mf
from ..format.bounded import ParseError, load_json
from ..format.limits import max_manifest_bytes
from ..format.outdir import UNITS_DIR, writing
from ..format.keys import make_key
from ..format.record import encode_sample_with_depth
from ..format.sample import DepthSample
from ..format.shards import ShardSink
from .converter import Converter, Skipped, as_skip
from .curation import Curator
from .limits import pixel_limit
from .plan import ConvertSpec, converter_for, curation_for

_CONVERTER_CACHE: dict[str, Converter] = {}
_CACHE_PID = [os.getpid()]


def reset_converter_cache() -> None:
    """A fresh converter per conversion: side files may have changed since the last one."""
    _CONVERTER_CACHE.clear()


def cached_converter(spec: ConvertSpec) -> Converter:
    """This process's converter for ``spec`` (built once per conversion and process)."""
    if _CACHE_PID[0] != os.getpid():  # a forked worker: never share the parent's open files
        _CONVERTER_CACHE.clear()
        _CACHE_PID[0] = os.getpid()
    key = json.dumps(spec.fingerprint(), sort_keys=True)
    if key not in _CONVERTER_CACHE:
        _CONVERTER_CACHE.clear()
        _CONVERTER_CACHE[key] = converter_for(spec)
    return _CONVERTER_CACHE[key]


def unit_name(u: int) -> str:
    return f"unit-{u:06d}"


#: under ``units/``: the pieces of units being prepared by several processes (:mod:`.fragments`)
FRAGMENTS_DIR = "fragments"


def fragment_path(out: Path, u: int, f: int) -> Path:
    return out / UNITS_DIR / FRAGMENTS_DIR / f"{unit_name(u)}-{f:04d}.part"


def remove_fragments(out: Path, u: int) -> None:
    """Every fragment file of unit ``u``, finished or not."""
    d = out / UNITS_DIR / FRAGMENTS_DIR
    for p in list(d.glob(f"{unit_name(u)}-*.part")) + list(d.glob(f".{unit_name(u)}-*.part.tmp")):
        p.unlink(missing_ok=True)


def add_skip(skipped: dict, reason: str, example: str) -> None:
    slot = skipped.setdefault(reason, {"count": 0, "examples": []})
    slot["count"] += 1
    if len(slot["examples"]) < mf.MAX_EXAMPLES:
        slot["examples"].append(example)


@dataclass
class Skip:
    """A skipped input (or frame of one), in input order."""

    reason: str
    example: str | None  # None where the reader had already kept enough examples of this reason


@dataclass
class Prepared:
    """One sample of a unit, read, encoded and screened by curation, awaiting the unit's in-order decisions
    (:func:`decide_samples`). Everything here depends on the sample alone, so samples can be prepared anywhere."""

    item: str
    key: str
    origin: dict[str, Any]
    sequence: str = ""
    members: dict[str, bytes] | None = None  # None for a repeat of a key prepared before it, or when not encodable
    record: dict[str, Any] | None = None
    error: str | None = None  # why it could not be encoded (invalid_sample)
    reason: str | None = None  # the curation screen's reason to drop it
    thumb: np.ndarray | None = None  # for the near-duplicate test
    #: where a fragment stored its members (:mod:`.fragments`): (fragment, offset, size), shard-cut estimate, index row
    blob: tuple[int, int, int] | None = None
    size_estimate: int = 0
    row: dict[str, Any] | None = None


def prepare_samples(spec: ConvertSpec, conv: Converter, items: list[str], curator: Curator, *,
                    level: int) -> Iterator[Skip | Prepared]:
    """Read, encode and screen every sample of ``items``, in order, with the skips where they happen."""
    seen_keys: set[str] = set()
    for item, samples in conv.read_unit(items):
        local: dict[str, dict] = {}  # guard's skips of this item, handed on as Skip events in order
        handed: dict[str, int] = {}
        for sample in guard(item, samples, local, _full_path(conv, item)):
            yield from _new_skips(local, handed)
            key = make_key(spec.source, sample.origin)
            if key in seen_keys:
                yield Prepared(item, key, sample.origin)
                continue
            seen_keys.add(key)
            try:
                # depth_m is what readers will decode (float16 rounding and all): curation judges that
                members, rec, depth_m = encode_sample_with_depth(
                    sample, source=spec.source, key=key, float_storage=spec.float_storage, level=level,
                    with_metres=curator.looks_at_depth)
            except Exception as e:  # a sample the input made impossible to encode; as_skip keeps what must stop
                if as_skip(e) is None:
                    raise
                yield Prepared(item, key, sample.origin, error=skip_example(item, str(e)))
                continue
            reason, thumb = curator.screen(key, depth_m, rec)
            yield Prepared(item, key, sample.origin, conv.sequence_of_sample(item, sample), members, rec,
                           reason=reason, thumb=thumb)
        yield from _new_skips(local, handed)


def _new_skips(local: dict[str, dict], handed: dict[str, int]) -> Iterator[Skip]:
    for reason, slot in local.items():
        for j in range(handed.get(reason, 0), slot["count"]):
            yield Skip(reason, slot["examples"][j] if j < len(slot["examples"]) else None)
        handed[reason] = slot["count"]


def decide_samples(events: Iterable[Skip | Prepared], curator: Curator, skipped: dict,
                   dropped: dict[str, int]) -> Iterator[Prepared]:
    """The kept samples of a unit's prepared stream; skips, repeats, unencodable samples and curation drops are
    counted into ``skipped`` and ``dropped``. Stateful (keys seen, stride positions, the last kept frame), so it runs
    once per unit over its events in input order, wherever they were prepared."""
    seen_keys: set[str] = set()
    for ev in events:
        if isinstance(ev, Skip):
            slot = skipped.setdefault(ev.reason, {"count": 0, "examples": []})
            slot["count"] += 1
            if ev.example is not None and len(slot["examples"]) < mf.MAX_EXAMPLES:
                slot["examples"].append(ev.example)
            continue
        if ev.key in seen_keys:
            add_skip(skipped, "duplicate_origin", f"{ev.item}: origin {ev.origin} appears twice")
            continue
        seen_keys.add(ev.key)
        if ev.error is not None:
            add_skip(skipped, "invalid_sample", ev.error)
            continue
        reason = curator.decide_screened(ev.sequence, ev.reason, ev.thumb)
        if reason is not None:
            dropped[reason] = dropped.get(reason, 0) + 1
            continue
        yield ev


def curated_samples(spec: ConvertSpec, conv: Converter, items: list[str], seq_offsets: dict[str, int] | None,
                    skipped: dict, dropped: dict[str, int], *,
                    level: int) -> Iterator[tuple[str, dict[str, bytes], dict]]:
    """``(key, members, record)`` of every sample of ``items`` that is kept; skips and curation drops are counted
    into ``skipped`` and ``dropped``. A real unit and a dry run both go through here, so they decide alike."""
    curator = Curator(curation_for(type(conv), spec.curation), seq_offsets)
    for ev in decide_samples(prepare_samples(spec, conv, items, curator, level=level), curator, skipped, dropped):
        yield ev.key, ev.members, ev.record


def _full_path(conv: Converter, item: str) -> str | None:
    try:
        return str(conv.path(item)) if conv.root is not None else None
    except Exception:  # a converter whose items are not paths (archive members, bag topics)
        return None


def run_unit(spec: ConvertSpec, u: int, items: list[str], seq_offsets: dict[str, int] | None = None) -> dict[str, Any]:
    """Convert one unit and commit it; returns its record. Safe to call again after a crash.

    A failure to read an input is that input's skip; a failure to write the output stops the unit with an
    :class:`~defm_data.format.outdir.OutputError` (the unit is redone by the next run)."""
    out = Path(spec.out)
    with pixel_limit(spec.max_pixels), writing(out):
        conv = cached_converter(spec)
        sink = open_unit(spec, u)
        skipped: dict[str, dict] = {}
        dropped: dict[str, int] = {}
        kept = 0
        try:
            for key, members, rec in curated_samples(spec, conv, items, seq_offsets, skipped, dropped,
                                                     level=spec.zstd_level):
                kept += 1
                sink.add(key, members, index_row(rec))
            shards, rows = sink.close()
        except BaseException:
            sink.abort()
            raise
        record = commit_unit(out, u, len(items), shards, rows, skipped, {"kept": kept, "dropped": dropped})
        remove_fragments(out, u)  # what an interrupted parallel attempt at this unit left
    return record


def open_unit(spec: ConvertSpec, u: int) -> ShardSink:
    """The shard sink of unit ``u``, after removing what an interrupted attempt left of its shards."""
    out = Path(spec.out)
    prefix = f"{spec.source}-{u:06d}"
    _remove_unit_leftovers(out, prefix)
    return ShardSink(out, prefix, max_count=spec.samples_per_shard, max_bytes=spec.max_shard_bytes)


def commit_unit(out: Path, u: int, num_items: int, shards: list, rows: list[dict], skipped: dict,
                curation: dict[str, Any]) -> dict[str, Any]:
    """Write the unit's index rows, then its record (the commit marker); returns the record."""
    units = out / UNITS_DIR
    units.mkdir(exist_ok=True)
    mf.write_index(units / f"{unit_name(u)}.parquet", rows)
    record = {"unit": u, "num_items": num_items, "shards": [s.to_json() for s in shards], "skipped": skipped,
              "curation": curation}
    mf.atomic_write_json(units / f"{unit_name(u)}.json", record)
    return record


def guard(item: str, samples: Iterable[DepthSample | Skipped], skipped: dict,
          full_path: str | None = None) -> Iterator[DepthSample]:
    """The samples of one input; a failure skips the rest of that input and is recorded with its reason.

    Which failures are the input's and which stop the run is :func:`~defm_data.convert.converter.as_skip`'s
    policy. Samples already yielded by a multi-frame input (a bag, a .sens stream) before the failure are kept,
    and ``Skipped`` markers it yields are counted without stopping it.
    """
    it = iter(samples)
    while True:
        try:
            sample = next(it)
        except StopIteration:
            return
        except BaseException as e:  # noqa: B036 - as_skip decides; anything it does not claim is re-raised
            skip = as_skip(e)
            if skip is None:
                raise
            add_skip(skipped, skip.reason, skip_example(item, skip.detail or skip.reason, full_path))
            return
        if isinstance(sample, Skipped):
            add_skip(skipped, sample.reason, skip_example(item, sample.detail or sample.reason, full_path))
            continue
        yield sample


def skip_example(item: str, detail: str, full_path: str | None = None) -> str:
    """``item: why``, naming the input once: a detail that already starts with it (by its full path or as given)
    is not prefixed again."""
    if full_path and full_path != item:
        detail = detail.replace(full_path, item)
    return detail if detail == item or detail.startswith((f"{item}:", f"{item} ")) else f"{item}: {detail}"


def index_row(rec: dict[str, Any]) -> dict[str, Any]:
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
        rec = load_json(p, max_bytes=max_manifest_bytes(), what="unit record")
    except ParseError:
        return None
    for s in rec["shards"]:
        sp = out / s["path"]
        if not sp.exists() or sp.stat().st_size != s["bytes"]:
            return None
    if not (out / UNITS_DIR / f"{unit_name(u)}.parquet").exists():
        return None
    return rec

