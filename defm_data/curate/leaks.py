"""Relative dedup (DINOv2's "against every evaluation set"): a training sample within ε′ of any evaluation
sample goes, reason ``eval_leak``, naming its nearest evaluation sample.

The search is exact (faiss's exhaustive inner-product search, one chunk of training rows against every
evaluation row), so no leak hides behind a cluster boundary, and ε′ may be far looser than the dedup ε
(DINOv2 used cos > 0.45). Cost is N × M products: the evaluation sets are small beside the training mixture.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from . import kmeans
from .executor import Runner, VectorSource
from .vectors import CHUNK_ROWS, unit_rows

#: training rows per task
TASK_ROWS = 8 * CHUNK_ROWS


@dataclass(frozen=True)
class LeakShared:
    vectors: VectorSource
    evaluation: np.ndarray   # (M, D) float32 unit rows


@dataclass
class Leaks:
    leaked: np.ndarray       # bool (N,)
    nearest: np.ndarray      # int64 (N,): the nearest evaluation row (-1 where not searched)
    similarity: np.ndarray   # float32 (N,)


def _leak_task(shared: LeakShared, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    out_s, out_i = [], []
    for a in range(0, len(rows), CHUNK_ROWS):
        s, i = kmeans.nearest(unit_rows(shared.vectors.array, rows[a:a + CHUNK_ROWS]), shared.evaluation, 1)
        out_s.append(s[:, 0])
        out_i.append(i[:, 0])
    return np.concatenate(out_s), np.concatenate(out_i)


def find_leaks(vectors: np.ndarray, rows: np.ndarray, evaluation: np.ndarray, eps: float, runner: Runner, *,
               progress: bool = False) -> Leaks:
    """Each of ``rows`` (sorted) against the unit rows ``evaluation``: leaked when ``1 − cos < eps``."""
    n = len(vectors)
    out = Leaks(np.zeros(n, bool), np.full(n, -1, np.int64), np.full(n, np.nan, np.float32))
    if not len(rows) or not len(evaluation) or eps <= 0:
        return out
    tasks = [rows[a:a + TASK_ROWS] for a in range(0, len(rows), TASK_ROWS)]
    bar = tqdm(total=len(rows), unit="row", desc="eval leaks", disable=not progress, leave=False)

    def on_result(i: int, res: tuple[np.ndarray, np.ndarray]) -> None:
        s, j = res
        r = tasks[i]
        out.nearest[r], out.similarity[r] = j, s
        out.leaked[r] = s > np.float32(1.0 - eps)
        bar.update(len(r))

    try:
        runner.map(_leak_task, LeakShared(VectorSource(vectors), np.ascontiguousarray(evaluation, np.float32)),
                   tasks, on_result)
    finally:
        bar.close()
    return out
