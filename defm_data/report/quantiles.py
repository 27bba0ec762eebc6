"""Exact quantiles of a float32 column read in batches, in memory that does not grow with the column.

Two passes over the same values. Each float32 is mapped to a uint32 whose order is the value order (the sign bit
flipped for positives, every bit for negatives). The first pass counts the top 16 bits of those keys (65 536
bins); the bins that hold the order statistics a quantile needs are then known, and the second pass counts the low
16 bits of the values inside those bins only, which pins each order statistic to its exact value. The result
equals ``numpy.quantile`` (its default, linear interpolation between neighbouring order statistics, in float64)
of the whole column, NaN and null values left out. Memory: 512 KiB for the first pass, and as much per distinct
bin the second pass needs (at most two per quantile).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

_BINS = 1 << 16


def ordered_keys(values: np.ndarray) -> np.ndarray:
    """uint32 keys whose unsigned order is the float32 order of ``values`` (no NaN among them)."""
    bits = np.ascontiguousarray(values, np.float32).view(np.uint32)
    negative = (bits >> np.uint32(31)).astype(bool)
    return np.where(negative, ~bits, bits | np.uint32(0x80000000))


def _value_of(key: int) -> float:
    bits = key & 0x7FFFFFFF if key & 0x80000000 else ~key & 0xFFFFFFFF
    return float(np.asarray([bits], np.uint32).view(np.float32)[0])


class ExactQuantiles:
    """``add`` every batch (pass 1), ``add_second`` every batch again (pass 2, only if :attr:`needs_second_pass`),
    then :meth:`result`. Also keeps the count, min and max (exact after pass 1)."""

    def __init__(self, qs: Sequence[float]):
        self.qs = [float(q) for q in qs]
        if any(not 0.0 <= q <= 1.0 for q in self.qs):
            raise ValueError(f"quantiles must lie in [0, 1], got {self.qs}")
        self.n = 0
        self._high = np.zeros(_BINS, np.int64)
        self._low: dict[int, np.ndarray] = {}
        self.min = float("nan")
        self.max = float("nan")

    @staticmethod
    def _finite(values: np.ndarray) -> np.ndarray:
        v = np.asarray(values, np.float32).ravel()
        return v[~np.isnan(v)]

    def add(self, values: np.ndarray) -> None:
        v = self._finite(values)
        if not v.size:
            return
        self.n += int(v.size)
        self._high += np.bincount(ordered_keys(v) >> np.uint32(16), minlength=_BINS)
        lo, hi = float(v.min()), float(v.max())
        self.min = lo if not self.min <= lo else self.min
        self.max = hi if not self.max >= hi else self.max

    def _ranks(self) -> list[tuple[int, int, float]]:
        """Per quantile: the ranks (0-based) of the two order statistics and the interpolation weight."""
        out = []
        for q in self.qs:
            pos = q * (self.n - 1)
            k = int(np.floor(pos))
            out.append((k, min(k + 1, self.n - 1), pos - k))
        return out

    def _bin_of_rank(self, cum: np.ndarray, rank: int) -> int:
        return int(np.searchsorted(cum, rank, side="right"))

    @property
    def needs_second_pass(self) -> bool:
        return self.n > 0

    def start_second_pass(self) -> None:
        cum = np.cumsum(self._high)
        self._cum = cum
        self._low = {self._bin_of_rank(cum, r): np.zeros(_BINS, np.int64)
                     for k, k1, _ in self._ranks() for r in (k, k1)}

    def add_second(self, values: np.ndarray) -> None:
        if not self._low:
            return
        v = self._finite(values)
        if not v.size:
            return
        keys = ordered_keys(v)
        high = keys >> np.uint32(16)
        for b, counts in self._low.items():
            sel = keys[high == b]
            if sel.size:
                counts += np.bincount(sel & np.uint32(0xFFFF), minlength=_BINS)

    def _order_statistic(self, rank: int) -> float:
        b = self._bin_of_rank(self._cum, rank)
        before = int(self._cum[b - 1]) if b else 0
        low = np.cumsum(self._low[b])
        j = int(np.searchsorted(low, rank - before, side="right"))
        return _value_of((b << 16) | j)

    def result(self) -> list[float]:
        """The quantiles (float64), NaN for an empty column."""
        if not self.n:
            return [float("nan")] * len(self.qs)
        out = []
        for k, k1, w in self._ranks():
            a, b = self._order_statistic(k), self._order_statistic(k1)
            d = b - a  # numpy's lerp: from the nearer end, so the result is exact at both ends
            out.append(b - d * (1 - w) if w >= 0.5 else a + d * w)
        return out
