"""Reading converted sets: ``iter_samples(path)`` yields ``{"key", "depth", "meta"}`` (+ ``"seg"``)."""
from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from ..format.codec import DEPTH_MEMBER, SEG_MEMBER
from ..format.manifest import load_manifest, resolve_set_dir
from ..format.record import SampleError, decode_members
from ..format.shards import ShardReadError, iter_tar_groups

#: the only member extensions a reader ever looks at; anything else in a shard is ignored unread
KNOWN_MEMBERS = ("json", DEPTH_MEMBER, SEG_MEMBER)


@dataclass
class ReadErrors:
    """Counts of what a reader skipped, by reason, with a few examples (visible to a training loop)."""

    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, reason: str, example: str) -> None:
        self.counts[reason] += 1
        ex = self.examples.setdefault(reason, [])
        if len(ex) < 5:
            ex.append(example)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_json(self) -> dict[str, Any]:
        return {"counts": dict(self.counts), "examples": self.examples}


def iter_shard(path: str | os.PathLike, *, errors: ReadErrors | None = None, with_seg: bool = True,
               skip: int = 0, stored: bool = False) -> Iterator[dict[str, Any]]:
    """Decoded samples of one shard. Corrupt samples and a truncated tail are skipped and counted.

    ``skip`` samples at the start are passed over without decoding (used by exact resume). ``stored=True`` yields
    the stored depth array as ``"stored"`` instead of metres (see :func:`defm_data.format.record.decode_members`).
    """
    errors = errors if errors is not None else ReadErrors()
    n = 0
    try:
        for key, members in iter_tar_groups(path, keep=KNOWN_MEMBERS):
            n += 1
            if n <= skip:
                continue
            try:
                yield decode_members(key, members, with_seg=with_seg, stored=stored)
            except (SampleError, ValueError) as e:
                errors.add("corrupt_sample", f"{path}: {e}")
    except ShardReadError as e:
        errors.add("truncated_or_corrupt_shard", str(e))


def shard_paths(path: str | os.PathLike) -> list[Path]:
    d = resolve_set_dir(path)
    m = load_manifest(d)
    return [d / s["path"] for s in m["shards"]]


def iter_samples(path: str | os.PathLike, *, errors: ReadErrors | None = None, with_seg: bool = True) -> Iterator[dict[str, Any]]:
    """Every sample of a converted set (a set directory or its manifest.json), in shard order."""
    for sp in shard_paths(path):
        yield from iter_shard(sp, errors=errors, with_seg=with_seg)
