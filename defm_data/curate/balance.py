"""Balanced sampling, top-down over a :class:`~.hierarchy.Hierarchy` (Vo et al. 2024).

The budget of the root is split over the top level's clusters by water-filling: a cap ``x`` with
``Σ min(x, size_i) = budget``, so small clusters are taken whole and large ones are cut to the same size;
each cluster's share is split over its children the same way, down to level 1, where a leaf strategy picks
that many of its samples (:data:`LEAF_STRATEGIES`: ``random`` — a seeded hash of the key, the paper's default —
or ``closest`` — nearest to the level-1 centroid first). Shares are integers; the units the cap leaves over go
to the uncapped clusters in a seeded order, so the total is exact.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..stream.plan import derive, mix64
from .hierarchy import Hierarchy


def waterfill(sizes: np.ndarray, budget: int, tiebreak: np.ndarray) -> np.ndarray:
    """Integer shares ``a_i ≤ sizes_i`` with ``Σ a = min(budget, Σ sizes)`` and every uncapped share within one
    of the common cap; the last units go to the uncapped items in ``tiebreak`` order (uint64, lower first)."""
    sizes = np.asarray(sizes, np.int64)
    out = np.zeros(len(sizes), np.int64)
    budget = int(min(budget, sizes.sum()))
    if budget <= 0:
        return out
    order = np.argsort(sizes, kind="stable")
    s = sizes[order]
    # cap reached at item r: everything before r taken whole, the rest share what is left
    before = np.concatenate([[0], np.cumsum(s)[:-1]])
    left = budget - before
    rest = len(s) - np.arange(len(s))
    whole = s * rest <= left  # item r (and all smaller) can be taken whole
    r = int(np.argmin(whole)) if not whole.all() else len(s)
    out[order[:r]] = s[:r]
    if r < len(s):
        remaining = int(left[r])
        k = len(s) - r
        cap, extra = divmod(remaining, k)
        idx = order[r:]
        out[idx] = cap
        if extra:
            pick = idx[np.lexsort((idx, tiebreak[idx]))[:extra]]
            out[pick] += 1
    return out


def _random(h: Hierarchy, key_hash: np.ndarray) -> np.ndarray:
    return key_hash


def _closest(h: Hierarchy, key_hash: np.ndarray) -> np.ndarray:
    # highest cosine first: order by the float's bits, flipped so that a larger cosine sorts lower
    return np.lexsort((key_hash, -h.leaf_sim.astype(np.float64)))


#: leaf strategy -> (hierarchy, seeded key hash of its rows) -> a sort key or order of its rows (first = taken first)
LEAF_STRATEGIES: dict[str, Callable[[Hierarchy, np.ndarray], np.ndarray]] = {
    "random": _random,
    "closest": _closest,
}


def _leaf_order(h: Hierarchy, strategy: str, key_hash: np.ndarray) -> np.ndarray:
    """The rows' positions grouped by level-1 cluster, each cluster's in the strategy's order."""
    k = LEAF_STRATEGIES[strategy](h, key_hash)
    if strategy == "random":
        return np.lexsort((np.arange(len(k)), k, h.labels[0]))
    rank = np.empty(len(k), np.int64)
    rank[k] = np.arange(len(k))
    return np.lexsort((rank, h.labels[0]))


def sample(h: Hierarchy, budget: int, *, strategy: str, key_hash: np.ndarray, seed: int) -> np.ndarray:
    """bool (len(h.rows),): the ``min(budget, len(h.rows))`` rows the balanced sampling keeps."""
    n = len(h.rows)
    top = h.levels - 1
    sizes = np.bincount(h.labels[top], minlength=h.counts[top])
    alloc = waterfill(sizes, budget, _ties(seed, top, h.counts[top]))
    for level in range(top, 0, -1):
        below = h.counts[level - 1]
        child_sizes = np.bincount(h.labels[level - 1], minlength=below)
        parent = h.parents[level - 1]
        child_alloc = np.zeros(below, np.int64)
        order = np.argsort(parent, kind="stable")
        cuts = np.searchsorted(parent[order], np.arange(h.counts[level] + 1))
        ties = _ties(seed, level - 1, below)
        for p in np.flatnonzero(alloc):
            kids = order[cuts[p]:cuts[p + 1]]
            child_alloc[kids] = waterfill(child_sizes[kids], int(alloc[p]), ties[kids])
        alloc = child_alloc
    pos = _leaf_order(h, strategy, key_hash)
    lab = h.labels[0][pos]
    first = np.searchsorted(lab, np.arange(h.counts[0]))
    rank_in_leaf = np.arange(n) - first[lab]
    keep = np.zeros(n, bool)
    keep[pos[rank_in_leaf < alloc[lab]]] = True
    return keep


def _ties(seed: int, level: int, k: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        return mix64(np.arange(k, dtype=np.uint64) ^ np.uint64(derive(seed, "waterfill", level)))


def entropy_bits(sizes: np.ndarray) -> float:
    """Shannon entropy (bits) of the distribution of samples over clusters."""
    p = np.asarray(sizes, np.float64)
    p = p[p > 0]
    if not len(p):
        return 0.0
    p /= p.sum()
    return float(-(p * np.log2(p)).sum())


def split_budget(total: int, shares: np.ndarray, available: np.ndarray) -> np.ndarray:
    """Integer budgets per source in proportion to ``shares``, none above its ``available``; a source that
    cannot fill its share gives the rest to the others (as the stream's caps do), largest remainders first."""
    from fractions import Fraction

    from ..stream.mixture import largest_remainder

    avail = np.asarray(available, np.int64)
    out = np.zeros(len(avail), np.int64)
    total = int(min(total, avail.sum()))
    active = [i for i in range(len(avail)) if shares[i] > 0 and avail[i] > 0]
    while total > 0 and active:
        w = [Fraction(float(shares[i])) for i in active]
        q = largest_remainder(total, w)
        over = [i for i, x in zip(active, q) if x > avail[i] - out[i]]
        if not over:
            for i, x in zip(active, q):
                out[i] += x
            break
        for i in over:
            total -= int(avail[i] - out[i])
            out[i] = avail[i]
            active.remove(i)
    return out
