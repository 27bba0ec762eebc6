"""Generated embeddings for the curation tests: concepts with a heavy tail and planted near-duplicate groups."""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from defm_data.curate.embeddings import MixtureEmbeddings


def planted(n: int = 4000, d: int = 32, concepts: int = 40, groups: int = 300, group_size: tuple[int, int] = (2, 7),
            noise: float = 0.04, seed: int = 0) -> np.ndarray:
    """``n`` rows around ``concepts`` centres, plus ``groups`` planted groups: copies of a row with a little noise."""
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((concepts, d))
    x = c[rng.integers(0, concepts, n)] + 0.9 * rng.standard_normal((n, d))
    out = [x]
    for r in rng.choice(n, size=groups, replace=False):
        k = int(rng.integers(*group_size))
        out.append(x[r] + noise * np.linalg.norm(x[r]) / np.sqrt(d) * rng.standard_normal((k, d)))
    return np.concatenate(out).astype(np.float32)


def mixture_embeddings(x: np.ndarray, sources: tuple[str, ...] = ("a",), *, source_id: np.ndarray | None = None,
                       keys: list[str] | None = None, status: np.ndarray | None = None,
                       valid_fraction: np.ndarray | None = None, digest: str = "test") -> MixtureEmbeddings:
    n = len(x)
    if source_id is None:
        source_id = np.minimum(np.arange(n) * len(sources) // max(n, 1), len(sources) - 1)
    return MixtureEmbeddings(tuple(sources), np.asarray(source_id, np.int32),
                             pa.array(keys if keys is not None else [f"k{i:07d}" for i in range(n)], pa.string()), x,
                             np.zeros(n, np.uint8) if status is None else np.asarray(status, np.uint8),
                             np.ones(n, np.float32) if valid_fraction is None else np.asarray(valid_fraction, np.float32),
                             digest)


def brute_pairs(x: np.ndarray, eps: float, rows: np.ndarray | None = None) -> set[tuple[int, int]]:
    """Every pair (i < j) with 1 - cos < eps, from float32 unit vectors compared in float64."""
    rows = np.arange(len(x)) if rows is None else rows
    u = (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32).astype(np.float64)[rows]
    s = u @ u.T
    i, j = np.nonzero(np.triu(s > 1 - eps, 1))
    return set(zip(rows[i].tolist(), rows[j].tolist()))


def unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)
