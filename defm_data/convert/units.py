"""One work unit: convert its inputs, write its shards, then its index rows, then its record.

The record (``units/unit-<u>.json``) is the commit marker: a unit without one is redone from scratch, after its
stray shards are removed, so every unit is safe to run again after a crash.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..format import manifest as mf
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


def reset_converter_cache() -> None:
    """A fresh converter per conversion: side files may have changed since the last one."""
    _CONVERTER_CACHE.clear()


def _cached_converter(spec: ConvertSpec) -> Converter:
    key = json.dumps(spec.fingerprint(), sort_keys=True)
    if key not in _CONVERTER_CACHE:
        _CONVERTER_CACHE.clear()
        _CONVERTER_CACHE[key] = converter_for(spec)
    return _CONVERTER_CACHE[key]


def unit_name(u: int) -> str:
    return f"unit-{u:06d}"


def add_skip(skipped: dict, reason: str, example: str) -> None:
    slot = skipped.setdefault(reason, {"count": 0, "examples": []})
    slot["count"] += 1
    if len(slot["examples"]) < mf.MAX_EXAMPLES:
        slot["examples"].append(example)


def curated_samples(spec: ConvertSpec, conv: Converter, items: list[str], seq_offsets: dict[str, int] | None,
                    skipped: dict, dropped: dict[str, int], *, level: int) -> Iterator[tuple[str, dict[str, bytes], dict]]:
    """``(key, members, record)`` of every sample of ``items`` that is kept; skips and curation drops are counted
    into ``skipped`` and ``dropped``. A real unit and a dry run both go through here, so they decide alike."""
    curator = Curator(curation_for(type(conv), spec.curation), seq_offsets)
    seen_keys: set[str] = set()
    for item, samples in conv.read_unit(items):
        for sample in guard(item, samples, skipped, _full_path(conv, item)):
            key = make_key(spec.source, sample.origin)
            if key in seen_keys:
                add_skip(skipped, "duplicate_origin", f"{item}: origin {sample.origin} appears twice")
                continue
            seen_keys.add(key)
            try:
                # depth_m is what readers will decode (float16 rounding and all): curation judges that
                members, rec, depth_m = encode_sample_with_depth(
                    sample, source=spec.source, key=key, float_storage=spec.float_storage, level=level)
            except Exception as e:  # a sample the input made impossible to encode; as_skip keeps what must stop
                if as_skip(e) is None:
                    raise
                add_skip(skipped, "invalid_sample", skip_example(item, str(e)))
                continue
            reason = curator.decide(key, conv.sequence_of_sample(item, sample), depth_m, rec)
            if reason is not None:
                dropped[reason] = dropped.get(reason, 0) + 1
                continue
            yield key, members, rec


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
        conv = _cached_converter(spec)
        prefix = f"{spec.source}-{u:06d}"
        _remove_unit_leftovers(out, prefix)
        sink = ShardSink(out, prefix, max_count=spec.samples_per_shard, max_bytes=spec.max_shard_bytes)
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
        units = out / UNITS_DIR
        units.mkdir(exist_ok=True)
        mf.write_index(units / f"{unit_name(u)}.parquet", rows)
        record = {"unit": u, "num_items": len(items), "shards": [s.to_json() for s in shards], "skipped": skipped,
                  "curation": {"kept": kept, "dropped": dropped}}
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

