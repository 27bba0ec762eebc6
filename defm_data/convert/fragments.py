"""Fragments: a work unit prepared in pieces by several processes and assembled into its shards in order.

A fragment task prepares its slice of the unit's inputs (:func:`defm_data.convert.units.prepare_samples`: read,
encode, screen) and writes each sample's tar members (:func:`defm_data.format.shards.member_bytes`) to
``units/fragments/unit-<u>-<f>.part``; what it returns is the slice's events without the bytes. When every fragment
of a unit is in, :func:`assemble_unit` runs the unit's in-order decisions over all events
(:func:`~defm_data.convert.units.decide_samples`: repeated keys, stride, near-duplicates) and copies the kept
samples' bytes into the unit's shards, cut exactly where a single process would cut them. Tar members do not
depend on their position, so the shards are byte-identical to a whole-unit run; only the index offsets are those
of the assembled shard. The unit then commits as always (index rows, then its record) and its fragments are
deleted; a crash before that leaves only files that the unit's next attempt removes.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Iterator

from ..format.outdir import writing
from ..format.shards import member_bytes, sample_size_estimate
from .curation import Curator
from .limits import pixel_limit
from .plan import ConvertSpec, FragmentTask, curation_for
from .units import Prepared, Skip, cached_converter, commit_unit, decide_samples, fragment_path, index_row, \
    open_unit, prepare_samples, remove_fragments


def run_fragment(spec: ConvertSpec, task: FragmentTask, items: list[str]) -> dict[str, Any]:
    """Prepare ``items`` (the fragment's slice of its unit), write their members; return the events."""
    with pixel_limit(spec.max_pixels), writing(spec.out):
        return _run_fragment(spec, task, items)


def _run_fragment(spec: ConvertSpec, task: FragmentTask, items: list[str]) -> dict[str, Any]:
    out = Path(spec.out)
    conv = cached_converter(spec)
    curator = Curator(curation_for(type(conv), spec.curation))  # only its stateless screen is used here
    final = fragment_path(out, task.unit, task.index)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.tmp")
    events: list[Skip | Prepared] = []
    pos = 0
    try:
        with open(tmp, "wb") as f:
            for ev in prepare_samples(spec, conv, items, curator, level=spec.zstd_level):
                if isinstance(ev, Prepared) and ev.members is not None:
                    blob = member_bytes(ev.key, ev.members)
                    f.write(blob)
                    ev = dataclasses.replace(ev, members=None, record=None, blob=(task.index, pos, len(blob)),
                                             size_estimate=sample_size_estimate(ev.members), row=index_row(ev.record))
                    pos += len(blob)
                events.append(ev)
        os.replace(tmp, final)  # no fsync: a fragment outlives no crash (its unit is redone)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return {"unit": task.unit, "fragment": task.index, "events": events}


def assemble_unit(spec: ConvertSpec, u: int, num_items: int, seq_offsets: dict[str, int] | None,
                  fragments: list[dict[str, Any]]) -> dict[str, Any]:
    """Decide unit ``u`` over its fragments' events (``fragments`` in order), write its shards from the fragment
    files, commit it and delete the fragments; returns the unit's record."""
    with writing(spec.out):
        return _assemble_unit(spec, u, num_items, seq_offsets, fragments)


def _assemble_unit(spec: ConvertSpec, u: int, num_items: int, seq_offsets: dict[str, int] | None,
                   fragments: list[dict[str, Any]]) -> dict[str, Any]:
    out = Path(spec.out)
    conv = cached_converter(spec)
    curator = Curator(curation_for(type(conv), spec.curation), seq_offsets)
    skipped: dict[str, dict] = {}
    dropped: dict[str, int] = {}
    kept = 0
    sink = open_unit(spec, u)
    data: dict[int, memoryview] = {}

    def events() -> Iterator[Skip | Prepared]:
        for frag in fragments:
            data.clear()  # one fragment's bytes in memory at a time
            data[frag["fragment"]] = memoryview(fragment_path(out, u, frag["fragment"]).read_bytes())
            yield from frag["events"]

    try:
        for ev in decide_samples(events(), curator, skipped, dropped):
            f, offset, size = ev.blob
            sink.add_raw(ev.key, data[f][offset:offset + size], ev.size_estimate, ev.row)
            kept += 1
        shards, rows = sink.close()
    except BaseException:
        sink.abort()
        raise
    record = commit_unit(out, u, num_items, shards, rows, skipped, {"kept": kept, "dropped": dropped})
    remove_fragments(out, u)
    return record
