"""Hostile shards for the reader tests: zstd bombs, hand-edited records, sets written from arbitrary members.

``write_set`` writes a finished set (shards, index, manifest with correct sha256s) from ``(key, members)`` pairs
exactly as the engine does, so a test can build a set that is consistent on disk but whose content is whatever
the test wants — what a buggy or hostile writer would produce.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from defm_data.convert.units import index_row
from defm_data.format import manifest as mf
from defm_data.format.record import encode_sample
from defm_data.format.sample import DepthSample
from defm_data.format.shards import ShardSink


def rle_frame(total: int, *, declare: bool = True, byte: int = 0) -> bytes:
    """A zstd frame of RLE blocks that decodes to ``total`` copies of ``byte``: ~4 bytes per 128 KiB, so 64 KiB
    expand to 2 GiB. ``declare=False`` leaves the content size out of the frame header."""
    block = 1 << 17
    out = bytearray(struct.pack("<I", 0xFD2FB528))
    out += bytes([0xE0]) + struct.pack("<Q", total) if declare else bytes([0x00, 7 << 3])  # window 128 KiB
    left = total
    while left > 0:
        n = min(block, left)
        left -= n
        out += ((1 if left == 0 else 0) | (1 << 1) | (n << 3)).to_bytes(3, "little") + bytes([byte])
    return bytes(out)


def sample_members(key: str, i: int = 0, *, h: int = 6, w: int = 8, seg: bool = False) -> tuple[dict[str, bytes], dict]:
    """An honest sample's members and record (codes 1000 + i mm, a few holes)."""
    codes = np.full((h, w), 1000 + i, np.uint16)
    codes[0, : i % w] = 0
    s = DepthSample(origin={"path": f"{i:06d}"}, codes=codes, divisor=1000.0, labels={"class": i % 7},
                    seg=(np.arange(h * w).reshape(h, w) % 3).astype(np.uint8) if seg else None,
                    seg_classes=["a", "b", "c"] if seg else None)
    return encode_sample(s, source=key.split("_")[0], key=key, level=1)


def with_record(members: dict[str, bytes], record: Any) -> dict[str, bytes]:
    """``members`` with the JSON record replaced (NaN/Infinity allowed, as a careless writer would emit)."""
    return {**members, "json": json.dumps(record).encode()}


def _row(members: dict[str, bytes]) -> dict:
    """An index row for whatever record the members carry; fields that do not fit the schema become null."""
    try:
        rec = json.loads(members["json"])
        row = index_row(rec)
    except (ValueError, KeyError, TypeError, AttributeError):
        return {}
    return {k: (v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else None) for k, v in row.items()}


def write_set(directory: Path, name: str, entries: Iterable[tuple[str, dict[str, bytes]]], *,
              per_shard: int = 1000) -> Path:
    """A finished set from raw ``(key, members)``: shards, index.parquet and a manifest whose sha256s match."""
    directory.mkdir(parents=True, exist_ok=True)
    sink = ShardSink(directory, name, max_count=per_shard)
    n = 0
    for key, members in entries:
        sink.add(key, members, _row(members))
        n += 1
    shards, rows = sink.close()
    for r in rows:
        for col in ("width", "height", "label"):
            if isinstance(r.get(col), float) or (isinstance(r.get(col), int) and abs(r[col]) >= 2**31):
                r[col] = None
    mf.write_index(directory / mf.INDEX_NAME, rows)
    man = mf.new_manifest(source=name, options={}, curation_options=None, shards=[s.to_json() for s in shards],
                          skipped={}, curation={"kept": n, "dropped": {}})
    mf.atomic_write_json(directory / mf.MANIFEST_NAME, man)
    return directory
