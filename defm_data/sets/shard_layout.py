"""``shard``'s decisions between its two passes, on columns: which samples go where, and where the shards are cut.

Everything here works on numpy columns over every input sample that passed the first pass, in input order (8
bytes a column a sample; never a Python object per sample):

* :func:`repeated_keys`: keys that appear more than once (by their seeded 64-bit hash, then compared as strings);
* :func:`~defm_data.convert.curation.first_by_hash`: the ``n`` samples of a mask that rank first by
  ``(hash, key)`` — the rule of the split and the subsample, exactly as sorting every key would decide;
* :class:`ShardCutter`: where :class:`~defm_data.format.shards.ShardSink` would close each shard for a sequence
  of samples, so the second pass can write every shard on its own, in parallel, to the bytes one sink writes.

A mask over the input rows (``keep``) is where a selection plugs in: it narrows what the split and the
subsample choose from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..convert.curation import first_by_hash

def repeated_keys(hashes: np.ndarray, keys_of: Callable[[np.ndarray], list[str]]) -> list[str]:
    """Keys of more than one row; ``keys_of(rows)`` gives the keys of some rows (only those whose hash repeats
    are ever asked for)."""
    order = np.argsort(hashes, kind="stable")
    s = hashes[order]
    same = np.flatnonzero(s[1:] == s[:-1])
    if not len(same):
        return []
    rows = np.unique(np.concatenate([order[same], order[same + 1]]))
    keys = keys_of(rows)
    seen: set[str] = set()
    dup: list[str] = []
    for k in keys:
        if k in seen and k not in dup:
            dup.append(k)
        seen.add(k)
    return dup


@dataclass(frozen=True)
class Selection:
    """Masks over the input rows: the new set's samples, and the validation set's."""

    out: np.ndarray
    val: np.ndarray


class SelectionError(ValueError):
    pass


def select(hashes: np.ndarray, keep: np.ndarray, *, val_fraction: float, target_count: int | None,
           keys_of: Callable[[np.ndarray], list[str]]) -> Selection:
    """The split and the subsample among the rows of ``keep``: the ``round(n · val_fraction)`` first by
    ``(hash, key)`` are the validation set, and of the rest the ``target_count`` first (all without one)."""
    n = int(np.count_nonzero(keep))
    n_val = int(round(n * val_fraction))
    val = first_by_hash(hashes, keep, n_val, keys_of)
    train = keep & ~val
    if target_count is None:
        return Selection(train, val)
    if target_count > n - n_val:
        raise SelectionError(f"--target-count {target_count} but only {n - n_val} samples available")
    return Selection(first_by_hash(hashes, train, target_count, keys_of), val)


class ShardCutter:
    """Where :class:`~defm_data.format.shards.ShardSink` closes each shard, for samples fed in the order they are
    written, a chunk at a time (an input shard's chosen rows): a shard closes before the sample that would make it
    hold more than ``max_count`` samples, or take it past ``max_bytes`` (its bytes so far plus the sample's
    ``estimate``; a shard always takes its first sample). ``out_size``: the bytes a sample adds. What it holds is
    the shard being cut and the cuts, never a column of every sample."""

    def __init__(self, *, max_count: int, max_bytes: int):
        self.max_count, self.max_bytes = max_count, max_bytes
        self.starts: list[int] = []  # the first sample of every shard
        self.seen = 0
        self._count = 0
        self._bytes = 0

    def feed(self, out_size: np.ndarray, estimate: np.ndarray) -> None:
        count, held = self._count, self._bytes
        for j, (size, est) in enumerate(zip(out_size.tolist(), estimate.tolist())):
            if not count or count >= self.max_count or held + est > self.max_bytes:
                self.starts.append(self.seen + j)
                count, held = 0, 0
            count += 1
            held += size
        self._count, self._bytes = count, held
        self.seen += len(out_size)

    def cuts(self) -> np.ndarray:
        """The first sample of every shard and, last, the number of samples."""
        return np.asarray(self.starts + [self.seen], np.int64)
