"""Curation: which decoded samples are kept, and why the others are not.

Every decision is a reason string counted in the manifest (``curation``). Decisions are deterministic and made
within one work unit in input order, so a resumed, parallel or Ray conversion decides exactly as a serial one.

* quality filters: minimum valid fraction, a sanity range for the median depth, near-constant frames;
* ``stride``: keep every N-th frame of a sequence (the sequence is the converter's ``sequence_of(item)``);
  positions count from the unit's first frame unless the engine passes ``seq_offsets`` (see
  :func:`sequence_offsets`), which makes the stride independent of how the plan is cut into units;
* near-duplicates: a frame whose downsampled log-depth differs from the last *kept* frame of the same sequence
  by less than ``dedup_threshold`` (mean absolute difference of log1p depth over pixels valid in both) is dropped;
* ``keep_fraction``: a seeded hash of the key decides, so the subset does not depend on order or on the units.
  (``--target-count`` is the engine's: it keeps exactly N *inputs* by a seeded hash of their names when the plan
  is made, before anything is decoded, and counts the rest as ``target_count`` in the manifest.)

The reasons, in the order they are tested (the first that applies is counted): see :data:`REASONS`.
Per-source defaults live on each converter (``Converter.curation_defaults``); command-line flags override them.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Callable, Iterable, Sequence

import cv2
import numpy as np

from ..util import seeded_hash64


#: every reason :meth:`Curator.decide` can return, in the order they are tested
REASONS = ("stride", "subsample", "low_valid_fraction", "depth_out_of_range", "near_constant", "near_duplicate")

#: a good default for noise-free *rendered* video (TartanAir, SHIFT, Replica ...): only a camera that did not move
#: between frames gives a mean |Δ log1p depth| this small, so only true repeats go
RENDERED_VIDEO_DEDUP = 0.002


@dataclass
class CurationOptions:
    min_valid_fraction: float = 0.05
    min_median_depth: float = 0.0
    max_median_depth: float = 1000.0
    min_depth_spread: float = 0.0  # metres between the 2nd and 98th percentile; 0 = off (near-constant frames)
    stride: int = 1
    dedup_threshold: float = 0.0  # mean |Δ log1p(depth)|; 0 = off. ~0.01 removes a static camera's repeats
    keep_fraction: float = 1.0
    seed: int = 0

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "CurationOptions":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _thumb(depth: np.ndarray, size: int = 32) -> np.ndarray:
    # nearest keeps holes as holes; log1p so a change of 1 cm at 0.5 m counts like 20 cm at 10 m
    t = cv2.resize(depth, (size, size), interpolation=cv2.INTER_NEAREST)
    return np.log1p(t)


class Curator:
    """Stateful per work unit; call :meth:`decide` for each sample in input order (or :meth:`screen` anywhere and
    then :meth:`decide_screened` in input order)."""

    def __init__(self, options: CurationOptions, seq_offsets: dict[str, int] | None = None):
        """``seq_offsets``: how many frames of each sequence came before this unit in the plan, so that
        ``stride`` counts positions in the whole sequence rather than restarting at every unit boundary."""
        self.o = options
        self._seen_in_seq: dict[str, int] = dict(seq_offsets or {})
        self._last_kept: dict[str, np.ndarray] = {}

    @property
    def looks_at_depth(self) -> bool:
        """Whether :meth:`screen` reads the depth itself (else the record's summary is enough)."""
        return self.o.min_depth_spread > 0 or self.o.dedup_threshold > 0

    def decide(self, key: str, sequence: str, depth_m: np.ndarray, summary: dict[str, float]) -> str | None:
        """None to keep, else the reason for dropping."""
        return self.decide_screened(sequence, *self.screen(key, depth_m, summary))

    def screen(self, key: str, depth_m: np.ndarray, summary: dict[str, float]) -> tuple[str | None, np.ndarray | None]:
        """The checks that look at one sample alone, for a sample decided later by :meth:`decide_screened`: the
        first reason that applies, else None and the thumbnail the near-duplicate test needs (None when it is off).
        Keeps no state, so samples can be screened anywhere, in any order."""
        reason = self._screen_reason(key, depth_m, summary)
        if reason is not None or self.o.dedup_threshold <= 0:
            return reason, None
        return None, _thumb(depth_m)

    def decide_screened(self, sequence: str, reason: str | None, thumb: np.ndarray | None) -> str | None:
        """:meth:`decide` for a sample already :meth:`screen`-ed, called in input order: the same decision."""
        if self._stride_drops(sequence):
            return "stride"
        if reason is not None:
            return reason
        return self._near_duplicate(sequence, thumb) if self.o.dedup_threshold > 0 else None

    def _stride_drops(self, sequence: str) -> bool:
        idx = self._seen_in_seq.get(sequence, 0)
        self._seen_in_seq[sequence] = idx + 1
        return self.o.stride > 1 and idx % self.o.stride != 0

    def _screen_reason(self, key: str, depth_m: np.ndarray, summary: dict[str, float]) -> str | None:
        o = self.o
        if o.keep_fraction < 1.0 and _hash01(key, o.seed) >= o.keep_fraction:
            return "subsample"
        if summary["valid_fraction"] < o.min_valid_fraction:
            return "low_valid_fraction"
        med = summary["depth_median"]
        if med < o.min_median_depth or med > o.max_median_depth:
            return "depth_out_of_range"
        if o.min_depth_spread > 0:
            valid = depth_m[depth_m > 0]
            if valid.size == 0:  # nothing to measure a spread on (reachable when min_valid_fraction is 0)
                return "near_constant"
            lo, hi = np.percentile(valid, [2, 98])
            if hi - lo < o.min_depth_spread:
                return "near_constant"
        return None

    def _near_duplicate(self, sequence: str, th: np.ndarray) -> str | None:
        prev = self._last_kept.get(sequence)
        if prev is not None:
            both = (th > 0) & (prev > 0)
            if both.any() and float(np.abs(th[both] - prev[both]).mean()) < self.o.dedup_threshold:
                return "near_duplicate"
        self._last_kept[sequence] = th
        return None


def first_by_hash(hashes: np.ndarray, mask: np.ndarray, n: int,
                  names_of: Callable[[np.ndarray], list[str]]) -> np.ndarray:
    """The rows of ``mask`` that are the ``n`` first by ``(hash, name)``, as a mask: the rule of ``--target-count``
    and of ``shard``'s split and subsample, exactly as sorting every ``(hash, name)`` pair would decide, on a numpy
    column of hashes. Ties of the hash at the cut are decided by the names, read (``names_of(rows)``) only for
    those rows."""
    out = np.zeros(len(hashes), bool)
    rows = np.flatnonzero(mask)
    if n <= 0 or not len(rows):
        return out
    if n >= len(rows):
        out[rows] = True
        return out
    h = hashes[rows]
    cut = np.partition(h, n - 1)[n - 1]
    below = rows[h < cut]
    out[below] = True
    tied = rows[h == cut]
    need = n - len(below)
    if need == len(tied):
        out[tied] = True
    else:
        names = names_of(tied)
        out[tied[sorted(range(len(tied)), key=lambda j: names[j])[:need]]] = True
    return out


def sequence_offsets(unit_items: Iterable[Sequence[str]], sequence_of) -> list[dict[str, int]]:
    """For each unit, the number of earlier frames of each of its sequences (the ``seq_offsets`` of its Curator)."""
    seen: dict[str, int] = {}
    out = []
    for items in unit_items:
        seqs = [sequence_of(it) for it in items]
        out.append({q: seen.get(q, 0) for q in dict.fromkeys(seqs)})
        for q in seqs:
            seen[q] = seen.get(q, 0) + 1
    return out


def _hash01(key: str, seed: int) -> float:
    return seeded_hash64(seed, key) / 2**64
