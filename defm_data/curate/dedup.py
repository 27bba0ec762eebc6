"""Semantic dedup over a whole mixture: clusters, exact pairs inside them, components, then a mode's rule.

1. :func:`~.partition.kmeans_tree` cuts the usable rows into clusters of about ``dedup_cluster_size``.
2. Every cluster's exact ε-pairs (with its guests, :mod:`.pairs`) become links; all links together give the
   connected components of the duplicate graph (scipy's, over N rows).
3. A mode's rule decides each component of two or more rows, read best first (:mod:`.policy`): ``semdedup``
   (:mod:`.semdedup`) or ``components`` (:mod:`.components`), both in :data:`DEDUP_MODES`.

Steps 2 and 3 are lists of tasks (a few clusters or components each) that the :class:`~.executor.Runner`
spreads; results are combined in task order.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from tqdm import tqdm

from . import components as components_mode
from . import semdedup as semdedup_mode
from .config import CurateConfig
from .executor import Runner, VectorSource
from .pairs import Links, PairShared, PairTask, _pair_task, components
from .partition import Partition, kmeans_tree
from .vectors import unit_rows

Decide = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]

#: mode name -> rule deciding one component (rows best first) -> (dropped, duplicate_of, similarity)
DEDUP_MODES: dict[str, Decide] = {
    "semdedup": semdedup_mode.decide,
    "components": components_mode.decide,
}

#: rows of work per task (clusters or components are packed in order until a task holds this many)
TASK_ROWS = 20000


def _pack(sizes: list[int], limit: int = TASK_ROWS) -> list[list[int]]:
    """Consecutive groups of indices whose sizes add up to about ``limit`` each."""
    out: list[list[int]] = []
    cur: list[int] = []
    total = 0
    for i, s in enumerate(sizes):
        cur.append(i)
        total += s
        if total >= limit:
            out.append(cur)
            cur, total = [], 0
    if cur:
        out.append(cur)
    return out


@dataclass
class Graph:
    partition: Partition
    component: np.ndarray   # int64 (N,): each row's component (its smallest row); -1 outside the rows
    pairs_found: int
    guests: int             # rows compared in a second cluster


def duplicate_graph(vectors: np.ndarray, rows: np.ndarray, thr: np.ndarray, cfg: CurateConfig, runner: Runner,
                    *, progress: bool = False) -> Graph:
    """Steps 1 and 2 of the module docstring over ``rows`` (sorted)."""
    part = kmeans_tree(vectors, rows, cluster_size=cfg.dedup_cluster_size, max_cluster_size=cfg.max_cluster_size,
                       coarse=cfg.coarse_clusters, margin=cfg.margin(), seed=cfg.seed, niter=cfg.niter,
                       runner=runner, label="dedup", progress=progress)
    guest = part.guest_of()
    homes, guests = part.groups(), part.groups(guest)
    packs = _pack([len(h) + len(g) for h, g in zip(homes, guests)])
    tasks = [PairTask(tuple((homes[u], guests[u]) for u in p)) for p in packs]
    results: list[Links | None] = [None] * len(tasks)
    bar = tqdm(total=len(rows), unit="row", desc="dedup pairs", disable=not progress, leave=False)

    def on_result(i: int, r: Links) -> None:
        results[i] = r
        bar.update(sum(len(h) for h, _ in tasks[i].clusters))

    try:
        runner.map(_pair_task, PairShared(VectorSource(vectors), thr), tasks, on_result)
    finally:
        bar.close()
    a = np.concatenate([r.a for r in results]) if results else np.zeros(0, np.int64)
    b = np.concatenate([r.b for r in results]) if results else np.zeros(0, np.int64)
    comp = components(len(vectors), a, b)
    inside = np.zeros(len(vectors), bool)
    inside[rows] = True
    comp = np.where(inside, comp, -1)
    return Graph(part, comp, int(sum(r.pairs for r in results)), int((guest >= 0).sum()))


def groups_of(component: np.ndarray, rows: np.ndarray, rank: np.ndarray) -> list[np.ndarray]:
    """The components of two or more of ``rows``, each best first, in order of their smallest row."""
    comp = component[rows]
    counts = np.bincount(comp, minlength=len(component)) if len(rows) else np.zeros(0, np.int64)
    multi = rows[counts[comp] > 1]
    if not len(multi):
        return []
    order = np.lexsort((rank[multi], component[multi]))
    multi = multi[order]
    cuts = np.flatnonzero(np.diff(component[multi])) + 1
    return np.split(multi, cuts)


@dataclass(frozen=True)
class DecideShared:
    vectors: VectorSource
    thr: np.ndarray
    mode: str


def _decide_task(shared: DecideShared, groups: tuple[np.ndarray, ...]) -> list[tuple[np.ndarray, ...]]:
    rule = DEDUP_MODES[shared.mode]
    out: list[tuple[np.ndarray, ...] | None] = [None] * len(groups)
    pairs = [i for i, g in enumerate(groups) if len(g) == 2]
    if pairs:
        # a component of two is one duplicate pair in every mode: the second goes (one product for them all)
        ab = np.stack([groups[i] for i in pairs])
        x = unit_rows(shared.vectors.array, ab.ravel()).reshape(len(pairs), 2, -1)
        cos = np.einsum("ij,ij->i", x[:, 0], x[:, 1])
        for i, (a, _), c in zip(pairs, ab, cos):
            out[i] = (np.array([False, True]), np.array([-1, a], np.int64), np.array([np.nan, c], np.float32))
    for i, g in enumerate(groups):
        if out[i] is None:
            out[i] = rule(shared.vectors.array, g, shared.thr)
    return out  # type: ignore[return-value]


@dataclass
class Decisions:
    dropped: np.ndarray      # bool (N,)
    duplicate_of: np.ndarray  # int64 (N,), -1 where none
    similarity: np.ndarray   # float32 (N,), NaN where none


def decide(vectors: np.ndarray, groups: list[np.ndarray], thr: np.ndarray, mode: str, runner: Runner, *,
           progress: bool = False) -> Decisions:
    """Step 3 of the module docstring: ``mode``'s rule over every group (a component, best first)."""
    n = len(vectors)
    out = Decisions(np.zeros(n, bool), np.full(n, -1, np.int64), np.full(n, np.nan, np.float32))
    packs = _pack([len(g) for g in groups])
    tasks = [tuple(groups[i] for i in p) for p in packs]
    bar = tqdm(total=sum(len(g) for g in groups), unit="row", desc=f"dedup ({mode})", disable=not progress,
               leave=False)

    def on_result(i: int, res: list[tuple[np.ndarray, ...]]) -> None:
        for g, (d, j, s) in zip(tasks[i], res):
            out.dropped[g], out.duplicate_of[g], out.similarity[g] = d, j, s
        bar.update(sum(len(g) for g in tasks[i]))

    try:
        runner.map(_decide_task, DecideShared(VectorSource(vectors), thr, mode), tasks, on_result)
    finally:
        bar.close()
    return out


def find_pairs(vectors: np.ndarray, rows: np.ndarray, thr: np.ndarray, cfg: CurateConfig
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every duplicate pair the clusters find, ``(i, j, cos)`` with ``i < j`` and no pair twice (for checks
    against brute force and for pictures; dedup itself keeps only links)."""
    from .pairs import unit_pairs

    part = kmeans_tree(vectors, rows, cluster_size=cfg.dedup_cluster_size, max_cluster_size=cfg.max_cluster_size,
                       coarse=cfg.coarse_clusters, margin=cfg.margin(), seed=cfg.seed, niter=cfg.niter,
                       runner=Runner(), label="dedup")
    homes, guests = part.groups(), part.groups(part.guest_of())
    ii, jj, ss = [], [], []
    for h, g in zip(homes, guests):
        for i, j, s in unit_pairs(vectors, h, g, thr):
            ii.append(np.minimum(i, j))
            jj.append(np.maximum(i, j))
            ss.append(s)
    if not ii:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    i, j, s = np.concatenate(ii), np.concatenate(jj), np.concatenate(ss)
    _, first = np.unique(i * len(vectors) + j, return_index=True)
    return i[first], j[first], s[first]
