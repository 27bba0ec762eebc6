"""The files that make a finished set of committed units: the index, then the manifest (last: it is what makes
the set exist)."""
from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq

from ..format import manifest as mf
from ..format import outdir
from .converter import Converter
from .plan import ConvertSpec, Plan, curation_for, load_input_report
from .units import UNITS_DIR, unit_name


def write_set_files(out: Path, plan: Plan, spec: ConvertSpec, conv: Converter, records: list[dict]) -> None:
    """The set's index (from the units' index rows in ``out/units``) and then its manifest, atomically."""
    shards: list[dict] = []
    skipped, ignored = load_input_report(out)
    curation: dict = {"kept": 0, "dropped": {"target_count": plan.dropped_by_target} if plan.dropped_by_target else {}}
    for rec in records:
        shards.extend(rec["shards"])
        mf.merge_skips(skipped, rec["skipped"])
        mf.merge_curation(curation, rec["curation"])
    # one unit's rows in memory at a time; the last two --part processes may finish together: each writes through
    # a temporary name of its own
    index_sha256 = mf.write_index_tables(out / mf.INDEX_NAME,
                                         (pq.read_table(out / UNITS_DIR / f"{unit_name(u)}.parquet")
                                          for u in range(len(records))),
                                         tmp_name=f".{mf.INDEX_NAME}.{os.getpid()}.tmp")
    man = mf.new_manifest(source=spec.source, options=spec.options,
                          curation_options=curation_for(type(conv), spec.curation).to_json(),
                          shards=shards, skipped=skipped, curation=curation,
                          extra={"input": spec.root, "converter_kind": conv.kind, "num_inputs": len(plan.items),
                                 "ignored": ignored,
                                 "storage": {"float": spec.float_storage, "zstd_level": spec.zstd_level}},
                          index_sha256=index_sha256)
    outdir.shared_write_json(out / mf.MANIFEST_NAME, man)
