"""SemDeDup's rule (Abbas et al. 2023), exact: a sample goes when it is within ε of a sample already kept.

Rows are visited best first (the keep policy's order); a row is dropped when its similarity to some kept row
clears the pair's threshold, and names the most similar such row. A duplicate group of any shape keeps a set
of rows no two of which are within ε, and a chain ``a ~ b ~ c`` with ``a`` and ``c`` apart keeps both ends
(DINOv2's components mode keeps one). The rule only looks along duplicate pairs, so it is decided per
connected component of the pair graph; a component is read in blocks of ``BLOCK`` rows, and only its kept rows
are held.
"""
from __future__ import annotations

import numpy as np

from .vectors import unit_rows

BLOCK = 1024


def decide(vectors: np.ndarray, rows: np.ndarray, thr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(dropped mask, duplicate_of row or -1, similarity or NaN)`` over ``rows`` (one component, best first)."""
    n = len(rows)
    dropped = np.zeros(n, bool)
    dup = np.full(n, -1, np.int64)
    sim = np.full(n, np.nan, np.float32)
    kept_rows = np.zeros(0, np.int64)
    kept_x = np.zeros((0, vectors.shape[1]), np.float32)
    for a in range(0, n, BLOCK):
        rb = rows[a:a + BLOCK]
        xb = unit_rows(vectors, rb)
        tb = thr[rb]
        d = np.zeros(len(rb), bool)
        j = np.full(len(rb), -1, np.int64)
        s_best = np.full(len(rb), np.nan, np.float32)
        if len(kept_rows):
            s = xb @ kept_x.T
            m = np.where(s > np.maximum(tb[:, None], thr[kept_rows][None, :]), s, -np.inf)
            best = np.argmax(m, axis=1)
            bs = m[np.arange(len(rb)), best]
            d = np.isfinite(bs)
            j[d], s_best[d] = kept_rows[best[d]], bs[d]
        rem = np.flatnonzero(~d)
        if len(rem) > 1:  # inside the block, in order: against the block's rows kept before
            w = xb[rem] @ xb[rem].T
            hit = np.tril(w > np.maximum(tb[rem][:, None], tb[rem][None, :]), -1)
            kept_local = np.ones(len(rem), bool)
            for i in np.flatnonzero(hit.any(axis=1)):
                cand = np.flatnonzero(hit[i, :i] & kept_local[:i])
                if len(cand):
                    kept_local[i] = False
                    c = cand[np.argmax(w[i, cand])]
                    d[rem[i]], j[rem[i]], s_best[rem[i]] = True, rb[rem[c]], w[i, c]
        dropped[a:a + len(rb)], dup[a:a + len(rb)], sim[a:a + len(rb)] = d, j, s_best
        keep = ~d
        kept_rows = np.concatenate([kept_rows, rb[keep]])
        kept_x = np.concatenate([kept_x, xb[keep]])
    return dropped, dup, sim
