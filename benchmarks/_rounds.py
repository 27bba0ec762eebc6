"""Rounds of interleaved benchmark rows, shared by the benchmarks that set a figure beside its floor.

A shared VM has slow spells of seconds to minutes. Rows run round by round, each round in an order rotated by one
(no row always follows the same one), and a ratio is taken within each round before the median over rounds, so a
slow spell slows both sides of a ratio alike.
"""
from __future__ import annotations

from typing import Sequence, TypeVar

import numpy as np

T = TypeVar("T")


def rotated(names: Sequence[T], r: int) -> list[T]:
    """The order of round ``r``: ``names`` rotated by ``r``."""
    k = r % len(names)
    return list(names[k:]) + list(names[:k])


def per_round_ratio(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """Median, min and max over rounds of ``a[r] / b[r]`` (rates of two rows measured in the same rounds)."""
    per_round = [x / y for x, y in zip(a, b)]
    return float(np.median(per_round)), min(per_round), max(per_round)
