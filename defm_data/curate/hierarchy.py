"""Hierarchical k-means (Vo et al. 2024, "Automatic Data Curation for Self-Supervised Learning"), built bottom-up.

Level 1 clusters the samples; level ``l`` clusters the centroids of level ``l − 1``, so a dense region of the
embedding space, which flat k-means fills with many small clusters, becomes one cluster a level or two up.
Each level may run resampling steps (:func:`~.partition.resample`): re-fit the centroids on the
``sample_size`` points nearest to each, which moves them from the modes towards a uniform cover of the
support — the property the balanced sampling of :mod:`.balance` relies on.

Level 1 is cut with the k-means tree of :mod:`.partition` (linear in N: a flat k-means into ``N / 64``
clusters would cost ``N² / 64``), with level 1's resampling steps inside each coarse cluster; the levels above
cluster at most ``N / 64`` centroids and run in this process.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..util import hash64
from . import kmeans
from .executor import Runner
from .partition import kmeans_tree, resample


@dataclass
class Hierarchy:
    """Cluster labels of ``rows`` at every level (level 1 first)."""

    rows: np.ndarray                 # the clustered rows (sorted)
    labels: list[np.ndarray]         # per level: int32 (len(rows),) cluster of each row
    parents: list[np.ndarray]        # per level below the top: int32 (k_l,) cluster of the level above
    leaf_sim: np.ndarray             # float32 (len(rows),): cosine to its level-1 centroid
    counts: list[int]                # clusters per level

    @property
    def levels(self) -> int:
        return len(self.labels)


def build(vectors: np.ndarray, rows: np.ndarray, ks: tuple[int, ...], *, resampling_steps: tuple[int, ...],
          sample_size: tuple[int, ...], coarse: int, seed: int, niter: int, runner: Runner,
          progress: bool = False) -> Hierarchy:
    """A hierarchy of ``len(ks)`` levels over ``rows`` (sorted), about ``ks[l]`` clusters at level ``l + 1``."""
    n = len(rows)
    size = max(1, math.ceil(n / max(1, ks[0])))
    part = kmeans_tree(vectors, rows, cluster_size=size, max_cluster_size=max(size, n), coarse=coarse,
                       margin=-np.inf, seed=hash64(f"{seed}:level1") % (2**31 - 1), niter=niter, runner=runner,
                       label="level 1", resampling_steps=int(resampling_steps[0]), sample_size=int(sample_size[0]),
                       progress=progress)
    # number the level-1 clusters densely (a cut may leave a child empty)
    used, lab = np.unique(part.home[rows], return_inverse=True)
    labels = [lab.astype(np.int32)]
    centroids = part.centroids[used]
    leaf_sim = part.home_sim[rows].astype(np.float32)
    parents: list[np.ndarray] = []
    counts = [len(used)]
    for level in range(1, len(ks)):
        k = max(1, min(int(ks[level]), len(centroids)))
        lseed = hash64(f"{seed}:level{level + 1}") % (2**31 - 1)
        if k == 1:
            c = centroids[:1]
        else:
            c = kmeans.train(centroids, k, seed=lseed, niter=niter)
            c = resample(centroids, c, steps=int(resampling_steps[level]), sample_size=int(sample_size[level]),
                         seed=lseed, niter=niter)
        _, ids = kmeans.nearest(centroids, c, 1)
        up, parent = np.unique(ids[:, 0], return_inverse=True)
        parents.append(parent.astype(np.int32))
        labels.append(parent[labels[-1]].astype(np.int32))
        centroids = c[up]
        counts.append(len(up))
    return Hierarchy(rows, labels, parents, leaf_sim, counts)
