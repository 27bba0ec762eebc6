"""Spherical k-means (faiss-cpu) and nearest-centroid search on unit vectors.

Training runs on a seeded subsample the caller draws (faiss's own subsampling is turned off, so the sample and
hence the centroids are a function of the seed alone); assignment is exact inner-product search, streamed by
the caller in chunks. faiss's k-means and exhaustive search give the same bits whatever the OpenMP thread count
(each centroid is summed by one thread in point order; each query's scores do not depend on the others), which
``tests/test_curate_dedup.py`` checks through the worker counts.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

import numpy as np

from .config import CurateError

#: k-means iterations (faiss's default; Vo et al. use 50 on GPU)
DEFAULT_NITER = 20
#: training points per centroid drawn for training (faiss's default cap is 256)
TRAIN_POINTS_PER_CENTROID = 128


def _faiss():
    try:
        import faiss
    except ImportError:  # a dependency of the package; only a broken install lacks it
        raise CurateError("curation needs faiss-cpu: pip install faiss-cpu") from None
    return faiss


@contextlib.contextmanager
def faiss_threads(n: int | None) -> Iterator[None]:
    """faiss's OpenMP threads set to ``n`` for the block (None: leave them), then restored. A forked worker
    inherits the caller's OpenMP setting, which the ``OMP_NUM_THREADS`` of :mod:`defm_data.parallel` no longer
    changes once faiss has started its pool."""
    if n is None:
        yield
        return
    faiss = _faiss()
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(int(n))
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def train(x: np.ndarray, k: int, *, seed: int, niter: int = DEFAULT_NITER,
          init: np.ndarray | None = None) -> np.ndarray:
    """``min(k, len(x))`` unit centroids of the unit rows ``x`` (float32, C order); ``init`` seeds them."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    n, d = x.shape
    if n == 0:
        raise ValueError("k-means of no points")
    k = max(1, min(int(k), n))
    if k == n and init is None:  # every point its own centroid
        return x.copy()
    faiss = _faiss()
    km = faiss.Kmeans(d, k, niter=int(niter), seed=int(seed) % (2**31 - 1), spherical=True, verbose=False,
                      max_points_per_centroid=1 << 30, min_points_per_centroid=1)
    if init is not None:
        km.train(x, init_centroids=np.ascontiguousarray(init[:k], dtype=np.float32))
    else:
        km.train(x)
    c = np.ascontiguousarray(km.centroids, dtype=np.float32)
    norms = np.linalg.norm(c, axis=1)
    norms[norms == 0] = 1.0
    return c / norms[:, None]


def nearest(x: np.ndarray, centroids: np.ndarray, top: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(cosine, centroid id) of the ``top`` nearest centroids of each unit row of ``x``, best first; columns past
    the number of centroids are ``-inf`` / ``-1``."""
    n = len(x)
    k = len(centroids)
    t = min(top, k)
    if n == 0:
        return np.zeros((0, top), np.float32), np.zeros((0, top), np.int64)
    faiss = _faiss()
    sims, ids = faiss.knn(np.ascontiguousarray(x, np.float32), np.ascontiguousarray(centroids, np.float32), t,
                          metric=faiss.METRIC_INNER_PRODUCT)
    if t < top:
        sims = np.concatenate([sims, np.full((n, top - t), -np.inf, np.float32)], axis=1)
        ids = np.concatenate([ids, np.full((n, top - t), -1, np.int64)], axis=1)
    return sims.astype(np.float32), ids.astype(np.int64)


def training_size(k: int, available: int) -> int:
    """How many points train ``k`` centroids: :data:`TRAIN_POINTS_PER_CENTROID` each, at most ``available``."""
    return min(available, max(k, k * TRAIN_POINTS_PER_CENTROID))
