"""Reading the chosen samples: whole ones for the grid (decoded to metres), only the record for the rest.

Every read goes through the format's checks (:func:`defm_data.format.tarscan.parse_sample`, the record validator,
bounded decoding) on the byte range the index gives, read through the stream's :class:`ShardFiles` (local
``pread`` or ranged GETs). A sample that fails is not an error of the report: it comes back with its reason and
message, and the report shows it as a gap and counts it.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator

import numpy as np

from .. import storage
from ..format.limits import MAX_JSON_BYTES
from ..format.record import SampleError, decode_members
from ..format.tarscan import BLOCK, TarFormatError, parse_header, parse_sample
from ..format.validate import RecordError, check_record
from ..stream.tario import ShardFiles
from .gather import ChosenRow

_KEEP = frozenset({"json", "depth.zst"})
#: bytes read first for a record alone: its header and a typical record fit, so one read usually does
_RECORD_PREFIX = 8192


@dataclass
class SampleView:
    """A chosen sample as the report shows it: its record and depth, or why it could not be read."""

    row: ChosenRow
    meta: dict[str, Any] | None = None
    depth: np.ndarray | None = None  # float32 metres, 0 = hole (grid samples only)
    reason: str | None = None  # a reader's counter name when the sample failed
    problem: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None


def _where(row: ChosenRow) -> str:
    return f"{storage.display(row.shard) if row.shard else '?'}@{row.offset}"


def _full(files: ShardFiles, row: ChosenRow) -> tuple[dict[str, Any], np.ndarray]:
    key, members = parse_sample(files.read(row.shard, row.offset, row.size), _KEEP, _where(row))  # type: ignore[arg-type]
    if key != row.key:
        raise SampleError(f"{_where(row)}: holds sample {key!r}, not {row.key!r} as its index row says",
                          reason="index_mismatch")
    s = decode_members(key, members, with_seg=False)
    return s["meta"], s["depth"]


def _record(files: ShardFiles, row: ChosenRow) -> dict[str, Any]:
    """The sample's record from the first member of its byte range (FORMAT.md: the record comes first)."""
    where = _where(row)
    head = files.read(row.shard, row.offset, min(row.size, _RECORD_PREFIX))  # type: ignore[arg-type]
    name, size, _ = parse_header(head[:BLOCK], where, row.offset)
    if name != f"{row.key}.json":
        raise SampleError(f"{where}: the first member is {name!r}, not {row.key}.json as its index row says",
                          reason="index_mismatch")
    if size > MAX_JSON_BYTES or BLOCK + size > row.size:
        raise SampleError(f"{where}: a record of {size} bytes does not fit the sample's {row.size}-byte range")
    if BLOCK + size > len(head):
        head = files.read(row.shard, row.offset, BLOCK + size)  # type: ignore[arg-type]
    try:
        meta = json.loads(head[BLOCK:BLOCK + size])
        return check_record(meta, row.key)
    except (ValueError, RecursionError, RecordError) as e:
        raise SampleError(f"{where}: {row.key}.json: {str(e)[:200]}") from None


def read_samples(rows: Iterable[ChosenRow], *, decode: int, files: ShardFiles | None = None) -> Iterator[SampleView]:
    """Each row's sample: the first ``decode`` rows whole (record and metres), the others' records only."""
    rows = list(rows)
    files = files or ShardFiles()
    files.prefetch([(r.shard, r.offset, r.size if i < decode else min(r.size, _RECORD_PREFIX))
                    for i, r in enumerate(rows) if r.shard and r.offset >= 0 and r.size > 0], restart=True)
    for i, row in enumerate(rows):
        view = SampleView(row)
        if row.shard is None or row.offset < 0 or row.size <= 0:
            view.reason, view.problem = "index_mismatch", f"{row.key}: its index row names no shard of the " \
                                                          "manifest or an impossible byte range"
        else:
            try:
                if i < decode:
                    view.meta, view.depth = _full(files, row)
                else:
                    view.meta = _record(files, row)
            except (TarFormatError, SampleError) as e:
                view.reason, view.problem = e.reason, storage.redact(str(e))
        yield view


@dataclass
class RecordSummary:
    """What the sampled records of a source say that the index does not: sensors, intrinsics, depth types."""

    read: int = 0
    failed: int = 0
    sensors: Counter = field(default_factory=Counter)
    depth_types: Counter = field(default_factory=Counter)
    projections: Counter = field(default_factory=Counter)
    with_intrinsics: int = 0
    fx: tuple[float, float] | None = None
    fy: tuple[float, float] | None = None

    def add(self, meta: dict[str, Any]) -> None:
        self.read += 1
        self.sensors[meta.get("sensor") if isinstance(meta.get("sensor"), str) else None] += 1
        self.depth_types[str(meta.get("depth_type"))] += 1
        proj = meta.get("projection")
        self.projections[proj if isinstance(proj, str) else (proj.get("kind", proj.get("type")) if isinstance(
            proj, dict) else None)] += 1
        k = meta.get("intrinsics")
        if isinstance(k, dict):
            self.with_intrinsics += 1
            fx, fy = float(k["fx"]), float(k["fy"])
            self.fx = (min(self.fx[0], fx), max(self.fx[1], fx)) if self.fx else (fx, fx)
            self.fy = (min(self.fy[0], fy), max(self.fy[1], fy)) if self.fy else (fy, fy)


def summarise(views: Iterable[SampleView]) -> RecordSummary:
    out = RecordSummary()
    for v in views:
        if v.meta is not None:
            out.add(v.meta)
        else:
            out.failed += 1
    return out
