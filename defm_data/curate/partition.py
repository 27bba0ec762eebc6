"""A k-means tree that cuts N unit vectors into clusters of a bounded size, in time linear in N.

A flat k-means into ``N / s`` clusters costs ``N² / s`` to assign; the tree first cuts the rows into at most
``coarse`` clusters (a spherical k-means trained on a seeded subsample, assignment streamed in chunks), then
cuts every coarse cluster of ``n`` rows into ``⌈n / s⌉`` clusters of its own (one task per coarse cluster, spread
over processes or Ray), and cuts again any cluster still larger than a hard maximum. Each cut is a
:class:`SplitTask`; a cut may run Vo et al.'s resampling steps (re-fit the centroids on the points closest to
them, which spreads centroids over the support instead of its densest modes).

Near-duplicates on either side of a boundary: besides its home cluster every row keeps its best *other* cluster
(``alt``), followed down the tree. A row whose cosine to that centroid is within ``margin`` of its cosine to its
own is a *guest* there: dedup compares it with that cluster's rows too. Two unit vectors within ε of each other
differ by ``√(2ε)``, so their cosines to any unit centroid differ by at most that; a margin of about half of it
catches the pairs a boundary would cut, at a fraction of the cost of comparing every row twice.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from ..util import hash64
from . import kmeans
from .executor import Runner, VectorSource
from .vectors import iter_unit_chunks, seeded_subsample, unit_rows


@dataclass
class Partition:
    """Clusters ("units") of a set of rows; arrays over all N rows, -1 where a row is not in the set."""

    home: np.ndarray        # int32: the row's cluster
    home_sim: np.ndarray    # float32: cosine to its centroid
    alt: np.ndarray         # int32: the best other cluster, -1 where none
    alt_sim: np.ndarray     # float32
    centroids: np.ndarray   # (U, D) float32 unit centroids
    margin: float

    @classmethod
    def single(cls, n: int, rows: np.ndarray, dim: int, margin: float) -> "Partition":
        home = np.full(n, -1, np.int32)
        home[rows] = 0
        return cls(home, np.zeros(n, np.float32), np.full(n, -1, np.int32), np.full(n, -np.inf, np.float32),
                   np.zeros((1, dim), np.float32), margin)

    @property
    def units(self) -> int:
        return len(self.centroids)

    def guest_of(self) -> np.ndarray:
        """int32 (N,): the cluster a row is a guest of, -1 where none."""
        ok = (self.alt >= 0) & (self.alt_sim >= self.home_sim - self.margin)
        return np.where(ok, self.alt, -1).astype(np.int32)

    def groups(self, which: np.ndarray | None = None) -> list[np.ndarray]:
        """The sorted rows of every unit (``which``: a per-row unit array, default ``home``)."""
        lab = self.home if which is None else which
        rows = np.flatnonzero(lab >= 0)
        order = np.argsort(lab[rows], kind="stable")
        rows = rows[order]
        bounds = np.searchsorted(lab[rows], np.arange(self.units + 1))
        return [rows[bounds[u]:bounds[u + 1]] for u in range(self.units)]

    def sizes(self) -> np.ndarray:
        return np.bincount(self.home[self.home >= 0], minlength=self.units)


@dataclass(frozen=True)
class SplitTask:
    members: np.ndarray     # sorted rows of the cluster being cut
    incoming: np.ndarray    # sorted rows whose best other cluster it is (within the margin)
    k: int
    seed: int
    niter: int
    resampling_steps: int = 0
    sample_size: int = 1


@dataclass
class SplitResult:
    centroids: np.ndarray
    best: np.ndarray        # per member: (sim, id) of its nearest and second-nearest new centroid
    best_sim: np.ndarray
    second: np.ndarray
    second_sim: np.ndarray
    incoming: np.ndarray    # per incoming row: its nearest new centroid
    incoming_sim: np.ndarray


def resample(x: np.ndarray, centroids: np.ndarray, *, steps: int, sample_size: int, seed: int,
             niter: int) -> np.ndarray:
    """Vo et al.'s resampling steps: keep the ``sample_size`` points of ``x`` closest to each centroid, re-fit
    k-means on them from the current centroids, repeat."""
    k = len(centroids)
    for step in range(steps):
        sims, ids = kmeans.nearest(x, centroids, 1)
        order = np.lexsort((-sims[:, 0], ids[:, 0]))  # by cluster, closest first
        lab = ids[order, 0]
        first = np.searchsorted(lab, np.arange(k))
        rank = np.arange(len(order)) - first[lab]
        keep = np.sort(order[rank < sample_size])
        if len(keep) <= k:
            break
        centroids = kmeans.train(x[keep], k, seed=seed + step + 1, niter=niter, init=centroids)
    return centroids


def fit(vs: VectorSource, t: SplitTask) -> np.ndarray:
    """The centroids of a cut: k-means on a seeded subsample of the members, then the resampling steps."""
    train_rows = seeded_subsample(t.members, kmeans.training_size(t.k, len(t.members)), t.seed)
    x = unit_rows(vs.array, train_rows)
    c = kmeans.train(x, t.k, seed=t.seed, niter=t.niter)
    if t.resampling_steps:
        c = resample(x, c, steps=t.resampling_steps, sample_size=t.sample_size, seed=t.seed, niter=t.niter)
    return c


def assign(vs: VectorSource, rows: np.ndarray, centroids: np.ndarray, top: int) -> tuple[np.ndarray, np.ndarray]:
    """(cosines, ids) of the ``top`` nearest centroids of ``rows``, chunk by chunk."""
    parts = [kmeans.nearest(u, centroids, top) for _, u in iter_unit_chunks(vs.array, rows)]
    if not parts:
        return np.zeros((0, top), np.float32), np.zeros((0, top), np.int64)
    return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


def _result(c: np.ndarray, members: tuple[np.ndarray, np.ndarray], incoming: tuple[np.ndarray, np.ndarray]
            ) -> SplitResult:
    (sims, ids), (isims, iids) = members, incoming
    return SplitResult(c, ids[:, 0].astype(np.int32), sims[:, 0], ids[:, 1].astype(np.int32), sims[:, 1],
                       iids[:, 0].astype(np.int32), isims[:, 0].astype(np.float32))


def split(vs: VectorSource, t: SplitTask) -> SplitResult:
    """Cut ``t.members`` into ``t.k`` clusters: members get their two nearest, incoming rows their nearest."""
    c = fit(vs, t)
    return _result(c, assign(vs, t.members, c, 2), assign(vs, t.incoming, c, 1))


def _split_task(vs: VectorSource, t: SplitTask) -> SplitResult:
    return split(vs, t)


def _assign_task(shared: tuple[VectorSource, np.ndarray], job: tuple[np.ndarray, int]) -> tuple[np.ndarray, ...]:
    vs, c = shared
    rows, top = job
    return assign(vs, rows, c, top)


#: a cut of more members than this fits here and spreads its assignment in tasks of this many rows
ASSIGN_TASK_ROWS = 1 << 16


def _split_wide(vs: VectorSource, t: SplitTask, runner: Runner) -> SplitResult:
    """:func:`split` of one large cluster (the coarse cut of every row): fitted here, assigned in tasks."""
    c = fit(vs, t)
    jobs = [(t.members[a:a + ASSIGN_TASK_ROWS], 2) for a in range(0, len(t.members), ASSIGN_TASK_ROWS)]
    jobs += [(t.incoming[a:a + ASSIGN_TASK_ROWS], 1) for a in range(0, len(t.incoming), ASSIGN_TASK_ROWS)]
    got: list = [None] * len(jobs)

    def on_result(i: int, r: tuple[np.ndarray, ...]) -> None:
        got[i] = r

    runner.map(_assign_task, (vs, c), jobs, on_result)
    cat = lambda rs, top: ((np.concatenate([r[0] for r in rs]), np.concatenate([r[1] for r in rs])) if rs  # noqa: E731
                           else (np.zeros((0, top), np.float32), np.zeros((0, top), np.int64)))
    n_m = -(-len(t.members) // ASSIGN_TASK_ROWS)
    return _result(c, cat(got[:n_m], 2), cat(got[n_m:], 1))


def refine(vs: VectorSource, part: Partition, cut: dict[int, int], *, seed: int, niter: int, runner: Runner,
           label: str, resampling_steps: int = 0, sample_size: int = 1, progress: bool = False) -> Partition:
    """``part`` with each unit ``u`` of ``cut`` replaced by ``cut[u]`` clusters of its rows (in place, so unit
    numbers stay in tree order); rows' best other clusters are followed into the cut units."""
    homes = part.groups()
    cut = {u: k for u, k in cut.items() if min(k, len(homes[u])) > 1}
    if not cut:
        return part
    guest = part.guest_of()
    incoming = part.groups(guest)
    units = sorted(cut)
    tasks = [SplitTask(homes[u], incoming[u], min(cut[u], len(homes[u])),
                       hash64(f"{seed}:{label}:{u}") % (2**31 - 1), niter, resampling_steps, sample_size)
             for u in units]
    results: list[SplitResult | None] = [None] * len(tasks)
    bar = tqdm(total=sum(len(t.members) for t in tasks), unit="row", desc=f"cluster ({label})", disable=not progress,
               leave=False)

    def on_result(i: int, r: SplitResult) -> None:
        results[i] = r
        bar.update(len(tasks[i].members))

    try:
        if len(tasks) == 1 and len(tasks[0].members) > ASSIGN_TASK_ROWS:
            on_result(0, _split_wide(vs, tasks[0], runner))
        else:
            runner.map(_split_task, vs, tasks, on_result)
    finally:
        bar.close()
    # new numbering: every old unit in order, a cut one replaced by its children
    new_count = np.ones(part.units, np.int64)
    for u, r in zip(units, results):
        new_count[u] = len(r.centroids)
    first = np.concatenate([[0], np.cumsum(new_count)[:-1]])
    old_to_new = first.astype(np.int32)
    centroids = np.empty((int(new_count.sum()), part.centroids.shape[1]), np.float32)
    keep_units = np.setdiff1d(np.arange(part.units), units)
    centroids[first[keep_units]] = part.centroids[keep_units]
    home = np.where(part.home >= 0, old_to_new[np.maximum(part.home, 0)], -1).astype(np.int32)
    home_sim = part.home_sim.copy()
    # a row's other cluster: a cut unit's is re-found among its children (incoming rows), or lost
    alt = np.where(part.alt >= 0, old_to_new[np.maximum(part.alt, 0)], -1).astype(np.int32)
    alt_sim = part.alt_sim.copy()
    was_cut = np.zeros(part.units, bool)
    was_cut[units] = True
    lost = (part.alt >= 0) & was_cut[np.maximum(part.alt, 0)]
    alt[lost], alt_sim[lost] = -1, -np.inf
    for u, t, r in zip(units, tasks, results):
        f = int(first[u])
        centroids[f:f + len(r.centroids)] = r.centroids
        home[t.members] = f + r.best
        home_sim[t.members] = r.best_sim
        alt[t.incoming] = f + r.incoming
        alt_sim[t.incoming] = r.incoming_sim
    for u, t, r in zip(units, tasks, results):  # a member's second child competes with its other cluster
        f = int(first[u])
        better = (r.second >= 0) & (r.second_sim > alt_sim[t.members])
        m = t.members[better]
        alt[m] = f + r.second[better]
        alt_sim[m] = r.second_sim[better]
    return Partition(home, home_sim, alt, alt_sim, centroids, part.margin)


def kmeans_tree(vectors: np.ndarray, rows: np.ndarray, *, cluster_size: int, max_cluster_size: int,
                coarse: int, margin: float, seed: int, niter: int, runner: Runner, label: str,
                resampling_steps: int = 0, sample_size: int = 1, progress: bool = False) -> Partition:
    """Clusters of about ``cluster_size`` of ``rows`` (sorted), none above ``max_cluster_size`` unless k-means
    cannot cut it (identical rows); see the module docstring."""
    vs = VectorSource(vectors)
    n = len(rows)
    part = Partition.single(len(vectors), rows, vectors.shape[1], margin)
    if n == 0:
        return part
    k0 = max(1, min(coarse, math.ceil(n / cluster_size)))
    if k0 > 1:  # the coarse cut: fitted here (a rough cut needs fewer iterations), its assignment spread
        part = refine(vs, part, {0: k0}, seed=seed, niter=max(1, niter // 2), runner=runner, label=f"{label}-coarse",
                      progress=progress)
    else:
        part.centroids = _mean_direction(vectors, rows)
        part.home_sim[rows] = _sims_to(vectors, rows, part.centroids[0])
    sizes = part.sizes()
    part = refine(vs, part, {u: math.ceil(int(s) / cluster_size) for u, s in enumerate(sizes)}, seed=seed,
                  niter=niter, runner=runner, label=label, resampling_steps=resampling_steps,
                  sample_size=sample_size, progress=progress)
    sizes = part.sizes()
    big = {u: math.ceil(int(s) / cluster_size) for u, s in enumerate(sizes) if s > max_cluster_size}
    return refine(vs, part, big, seed=seed, niter=niter, runner=runner, label=f"{label}-split", progress=progress)


def _mean_direction(vectors: np.ndarray, rows: np.ndarray) -> np.ndarray:
    s = np.zeros(vectors.shape[1], np.float64)
    for _, u in iter_unit_chunks(vectors, rows):
        s += u.sum(axis=0, dtype=np.float64)
    norm = np.linalg.norm(s)
    return (s / (norm if norm > 0 else 1.0)).astype(np.float32)[None, :]


def _sims_to(vectors: np.ndarray, rows: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.concatenate([u @ c for _, u in iter_unit_chunks(vectors, rows)]) if len(rows) else np.zeros(0, np.float32)
