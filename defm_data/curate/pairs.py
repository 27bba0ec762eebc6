"""Exact ε-pairs inside each cluster, in blocks of bounded memory, and the components they join.

A pair ``(i, j)`` is a duplicate when ``1 − cos(i, j) < min(ε_i, ε_j)``: each row carries the threshold of its
source (``thr = 1 − ε``, ``+inf`` where ε is 0), and a pair must clear both. Inside a cluster every pair of its own
rows is compared, and each own row with each guest (a row of a neighbouring cluster near the boundary, see
:mod:`.partition`); two guests meet in their own clusters. Similarities come from float32 products of unit
vectors in blocks of ``BLOCK`` × ``BLOCK`` (16 MiB), so a cluster of any size fits.

The decisions downstream only need which rows are connected, so a cluster's pairs are reduced to links (every
row of a local component to its first row) as they are found: at most one link per row, however dense the
duplicates.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .executor import VectorSource
from .vectors import unit_rows

BLOCK = 2048


def thresholds(eps: np.ndarray) -> np.ndarray:
    """Per-row similarity thresholds ``1 − ε`` (float32); ``+inf`` where ε ≤ 0 (no pair ever clears it)."""
    eps = np.asarray(eps, np.float64)
    return np.where(eps > 0, 1.0 - eps, np.inf).astype(np.float32)


def _blocks(vectors: np.ndarray, rows: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(rows[a:a + BLOCK], unit_rows(vectors, rows[a:a + BLOCK])) for a in range(0, len(rows), BLOCK)]


def _hits(s: np.ndarray, ta: np.ndarray, tb: np.ndarray, upper: bool) -> tuple[np.ndarray, np.ndarray]:
    """Positions of ``s[p, q] > max(ta[p], tb[q])`` (with ``p < q`` when ``upper``): a scan against the lowest
    threshold first, then the exact test on the few candidates."""
    lo = min(ta.min(initial=np.inf), tb.min(initial=np.inf))
    if not np.isfinite(lo):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    p, q = np.nonzero(s > lo)
    if upper:
        m = p < q
        p, q = p[m], q[m]
    m = s[p, q] > np.maximum(ta[p], tb[q])
    return p[m], q[m]


def unit_pairs(vectors: np.ndarray, home: np.ndarray, guests: np.ndarray, thr: np.ndarray
               ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(i, j, cos)`` (global rows, i from ``home``) of every duplicate pair of the cluster: home × home
    (``i < j``) and home × guests. Yields one array triple per block pair."""
    hb = _blocks(vectors, home)
    gb = _blocks(vectors, guests) if len(guests) else []
    for a, (ra, xa) in enumerate(hb):
        ta = thr[ra]
        for b in range(a, len(hb)):
            rb, xb = hb[b]
            s = xa @ xb.T
            p, q = _hits(s, ta, thr[rb], a == b)
            if len(p):
                yield ra[p], rb[q], s[p, q]
        for rg, xg in gb:
            s = xa @ xg.T
            p, q = _hits(s, ta, thr[rg], False)
            if len(p):
                yield ra[p], rg[q], s[p, q]


@dataclass(frozen=True)
class PairShared:
    vectors: VectorSource
    thr: np.ndarray          # float32 (N,)


@dataclass(frozen=True)
class PairTask:
    clusters: tuple[tuple[np.ndarray, np.ndarray], ...]   # (home rows, guest rows) per cluster, sorted


@dataclass
class Links:
    a: np.ndarray   # int64 global rows: a[k] and b[k] are in one component
    b: np.ndarray
    pairs: int      # duplicate pairs found (before the reduction)


def cluster_links(vectors: np.ndarray, home: np.ndarray, guests: np.ndarray, thr: np.ndarray) -> Links:
    """The components of one cluster's duplicate pairs, as links (see the module docstring)."""
    nodes = np.concatenate([home, guests])
    order = np.argsort(nodes, kind="stable")
    sorted_nodes = nodes[order]
    n = len(nodes)
    lab = np.arange(n, dtype=np.int64)
    found = 0
    for i, j, _ in unit_pairs(vectors, home, guests, thr):
        found += len(i)
        p = order[np.searchsorted(sorted_nodes, i)]
        q = order[np.searchsorted(sorted_nodes, j)]
        src = np.concatenate([np.arange(n), p])
        dst = np.concatenate([lab, q])
        g = coo_matrix((np.ones(len(src), np.int8), (src, dst)), shape=(n, n)).tocsr()
        _, comp = connected_components(g, directed=False)
        first = np.full(comp.max() + 1, n, np.int64)
        np.minimum.at(first, comp, np.arange(n))
        lab = first[comp]
    linked = np.flatnonzero(lab != np.arange(n))
    return Links(nodes[linked].astype(np.int64), nodes[lab[linked]].astype(np.int64), found)


def _pair_task(shared: PairShared, t: PairTask) -> Links:
    parts = [cluster_links(shared.vectors.array, h, g, shared.thr) for h, g in t.clusters]
    if not parts:
        return Links(np.zeros(0, np.int64), np.zeros(0, np.int64), 0)
    return Links(np.concatenate([p.a for p in parts]), np.concatenate([p.b for p in parts]),
                 sum(p.pairs for p in parts))


def components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """int64 (n,): each row's component, numbered by its smallest row (a row alone is its own)."""
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n)).tocsr()
    _, comp = connected_components(g, directed=False)
    first = np.full(comp.max() + 1 if n else 0, n, np.int64)
    np.minimum.at(first, comp, np.arange(n))
    return first[comp]
