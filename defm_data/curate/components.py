"""DINOv2's rule (Oquab et al. 2023): one sample kept per connected component of the duplicate pairs.

Every other member of the component goes and names the kept one, with their own cosine similarity: in a chain
``a ~ b ~ c`` the kept ``a`` and a dropped ``c`` may be further apart than ε, which is what the rule means.
"""
from __future__ import annotations

import numpy as np

from .vectors import unit_rows

BLOCK = 8192


def decide(vectors: np.ndarray, rows: np.ndarray, thr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(dropped mask, duplicate_of row or -1, similarity or NaN)`` over ``rows`` (one component, best first)."""
    n = len(rows)
    dropped = np.ones(n, bool)
    dropped[0] = False
    dup = np.full(n, rows[0], np.int64)
    dup[0] = -1
    sim = np.full(n, np.nan, np.float32)
    kept = unit_rows(vectors, rows[:1])[0]
    for a in range(1, n, BLOCK):
        sim[a:a + BLOCK] = unit_rows(vectors, rows[a:a + BLOCK]) @ kept
    return dropped, dup, sim
