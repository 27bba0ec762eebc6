"""Reading embedding rows as unit vectors, a bounded slice at a time.

Every curation step compares directions (cosine similarity), so rows are read as float32 and divided by their
norm as they are read; the (N, D) matrix itself stays where it is (a ``np.memmap`` of a 46 GB store stays on
disk). Reads are in row order where the caller gives sorted rows, which keeps a memory map's reads sequential.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

#: rows read per step when streaming the whole matrix (8192 × 384 float32 = 12 MiB)
CHUNK_ROWS = 8192


def unit_rows(vectors: np.ndarray, rows: np.ndarray | slice) -> np.ndarray:
    """``vectors[rows]`` as C-contiguous float32 unit vectors (the caller passes rows with a usable embedding)."""
    x = np.array(vectors[rows], dtype=np.float32, order="C", copy=True)
    norms = np.sqrt(np.einsum("ij,ij->i", x, x))
    norms[norms == 0] = 1.0
    x /= norms[:, None]
    return x


def iter_unit_chunks(vectors: np.ndarray, rows: np.ndarray, chunk: int = CHUNK_ROWS
                     ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(row ids, unit vectors)`` for ``rows`` (sorted ascending), ``chunk`` rows at a time."""
    for a in range(0, len(rows), chunk):
        ids = rows[a:a + chunk]
        if len(ids) and ids[-1] - ids[0] + 1 == len(ids):  # a contiguous run: one slice, no fancy index
            yield ids, unit_rows(vectors, slice(int(ids[0]), int(ids[-1]) + 1))
        else:
            yield ids, unit_rows(vectors, ids)


def seeded_subsample(rows: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` of ``rows`` drawn without replacement by a seeded generator, returned sorted (all when ``n`` ≥ len)."""
    if n >= len(rows):
        return rows
    pick = np.random.default_rng(seed).choice(len(rows), size=n, replace=False)
    return rows[np.sort(pick)]
