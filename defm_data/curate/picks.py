"""Which samples the pictures of a selection show, chosen the same way wherever they are drawn: ``curate``'s PNGs
(:mod:`.pictures`, from the result in memory) and the galleries of ``defm-data report --selection``
(:mod:`defm_data.report.selection`, from ``selection.parquet`` in batches), so both show the same samples.

* :class:`LargestClusters` — the largest clusters of a level (most members; the smaller id first on a tie), and
  of each its first kept members in row order, then its first dropped ones, the dropped taking at most half of
  the places while there are kept ones to show: a cluster should look like what is kept of it, and show what
  balancing cut. Two passes over the rows: :meth:`~LargestClusters.count`, then :meth:`~LargestClusters.offer`.
* :class:`DuplicatePairs` — removed duplicates to show beside the sample each duplicates: the least similar half
  first (where ε decides), then the rest with the smallest seeded hash of their key (an even spread over the
  others, the same whatever the batching).

Both take rows in batches, in the selection's row order, and hold only what they show (the cluster counts: one
entry per cluster of the level).
"""
from __future__ import annotations

import heapq
from collections import Counter
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from .policy import key_hash

CLUSTERS = 8
PER_CLUSTER = 8
PAIRS = 12
#: distinct cluster ids a level may have before the clusters are not drawn (a hostile file stays small)
MAX_CLUSTERS = 1 << 20

Payload = Callable[[np.ndarray], list[Any]]


class LargestClusters:
    """The largest clusters of one level and the members shown of each (see the module docstring)."""

    def __init__(self, clusters: int = CLUSTERS, per_cluster: int = PER_CLUSTER):
        self.clusters, self.per_cluster = int(clusters), int(per_cluster)
        self._kept: Counter = Counter()
        self._dropped: Counter = Counter()
        self.too_many = False
        self._quota: dict[int, list[int]] | None = None  # cluster -> [kept places, dropped places] still open
        self._members: dict[int, tuple[list[Any], list[Any]]] = {}

    def count(self, labels: np.ndarray, kept: np.ndarray) -> None:
        """First pass: ``labels`` (int, < 0 where a row has no cluster) and ``kept`` (bool) of a batch of rows."""
        if self.too_many:
            return
        labels, kept = np.asarray(labels), np.asarray(kept, bool)
        for counter, rows in ((self._kept, kept), (self._dropped, ~kept)):
            ids, n = np.unique(labels[rows & (labels >= 0)], return_counts=True)
            counter.update(dict(zip(ids.tolist(), n.tolist())))
        if len(self._kept.keys() | self._dropped.keys()) > MAX_CLUSTERS:
            self.too_many = True
            self._kept.clear()
            self._dropped.clear()

    @property
    def num_clusters(self) -> int:
        return len(self._kept.keys() | self._dropped.keys())

    def largest(self) -> list[tuple[int, int, int]]:
        """``(cluster, members, kept members)`` of the clusters shown, largest first."""
        sizes = {c: self._kept[c] + self._dropped[c] for c in self._kept.keys() | self._dropped.keys()}
        top = sorted(sizes, key=lambda c: (-sizes[c], c))[:self.clusters]
        return [(c, sizes[c], self._kept[c]) for c in top]

    def offer(self, labels: np.ndarray, kept: np.ndarray, payload: Payload) -> None:
        """Second pass, the same rows in the same order: ``payload(rows of this batch)`` makes their items."""
        if self._quota is None:
            self._quota = {}
            for c, size, n_kept in self.largest():
                n_dropped = size - n_kept
                show_kept = min(n_kept, self.per_cluster - min(n_dropped, self.per_cluster // 2))
                self._quota[c] = [show_kept, min(n_dropped, self.per_cluster - show_kept)]
                self._members[c] = ([], [])
        labels, kept = np.asarray(labels), np.asarray(kept, bool)
        open_ = [c for c, q in self._quota.items() if q[0] or q[1]]
        if not open_:
            return
        here = np.flatnonzero(np.isin(labels, open_))
        for c in open_:
            mine = here[labels[here] == c]
            q = self._quota[c]
            for side, rows in enumerate((mine[kept[mine]], mine[~kept[mine]])):
                take = rows[:q[side]]
                if len(take):
                    self._members[c][side].extend(payload(take))
                    q[side] -= len(take)

    @property
    def members(self) -> dict[int, list[Any]]:
        """Per cluster shown (largest first): its kept members shown, then its dropped ones."""
        return {c: kept + dropped for c, (kept, dropped) in self._members.items()}


class DuplicatePairs:
    """Removed duplicates to show (see the module docstring); offer only the rows dropped as duplicates."""

    def __init__(self, pairs: int = PAIRS, seed: int = 0):
        self.pairs, self.seed = int(pairs), int(seed)
        self._lowest: list[tuple[float, int, Any]] = []  # max-heap by (similarity, order), as negatives
        self._hashed: list[tuple[int, int, Any]] = []  # max-heap by (hash, order), as negatives
        self._order = 0

    def offer(self, keys: pa.Array | pa.ChunkedArray, similarity: np.ndarray, payload: Payload) -> None:
        n = len(similarity)
        if not n or self.pairs <= 0:
            return
        sim = np.nan_to_num(np.asarray(similarity, np.float64), nan=np.inf)
        order = self._order + np.arange(n)
        self._order += n
        hashes = key_hash(keys, self.seed, purpose="pictures")
        low_k, hash_k = self.pairs // 2, self.pairs
        cand_low = np.lexsort((order, sim))[:low_k]
        cand_hash = np.lexsort((order, hashes))[:hash_k]
        rows = np.union1d(cand_low, cand_hash)
        items = dict(zip(rows.tolist(), payload(rows)))
        for i in cand_low.tolist():
            _push(self._lowest, (-sim[i], -int(order[i]), items[i]), low_k)
        for i in cand_hash.tolist():
            _push(self._hashed, (-int(hashes[i]), -int(order[i]), items[i]), hash_k)

    @property
    def chosen(self) -> list[Any]:
        """The least similar first (most similar of them last), then the hash's choice of the others."""
        lowest = sorted(self._lowest, key=lambda t: (-t[0], -t[1]))
        taken = {-t[1] for t in lowest}
        rest = [t for t in sorted(self._hashed, key=lambda t: (-t[0], -t[1])) if -t[1] not in taken]
        return [t[2] for t in lowest] + [t[2] for t in rest[:self.pairs - len(lowest)]]


def _push(heap: list, item: tuple, k: int) -> None:
    """Keep the ``k`` smallest items (stored negated, so the heap's top is the largest of them)."""
    if len(heap) < k:
        heapq.heappush(heap, item)
    elif item > heap[0]:
        heapq.heapreplace(heap, item)
