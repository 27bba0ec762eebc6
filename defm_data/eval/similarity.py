"""How closely one encoder's features follow another's on the same samples: linear CKA.

Distillation trains a student to reproduce its teacher's features, so this is what it must show even when the
teacher is weak (a few CPU minutes of pretraining): a distilled student's features should be far closer to the
teacher's than the same network's at random initialisation, whatever the kNN accuracy of either.

Linear CKA (centred kernel alignment, Kornblith et al. 2019) of ``X`` (n × p) and ``Y`` (n × q), both centred over
the n samples: ``‖YᵀX‖²_F / (‖XᵀX‖_F · ‖YᵀY‖_F)``. It is 1 when ``Y`` is an orthogonal transform and rescaling of
``X``, near 0 for unrelated features, and needs no trained projection between the two widths. Two numbers per pair:
the global feature (ViT cls token / CNN pooled C5, what the DINO loss distils) over the samples, and the dense
maps (ViT patch tokens / CNN F/16 map, what the iBOT loss distils) over every (sample, position) when the two
grids have the same size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .features import FeatureOptions, SetPaths, extract_features
from .results import ProbeResult


def linear_cka(x: np.ndarray, y: np.ndarray) -> float:
    """Linear CKA of two feature matrices over the same rows (float64; see the module docstring)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    y = np.asarray(y, np.float64).reshape(len(y), -1)
    if len(x) != len(y):
        raise ValueError(f"linear_cka: {len(x)} rows against {len(y)}")
    if len(x) < 2:
        raise ValueError("linear_cka: needs at least two rows")
    x = x - x.mean(axis=0)
    y = y - y.mean(axis=0)
    xx, yy = np.linalg.norm(x.T @ x), np.linalg.norm(y.T @ y)
    if xx == 0 or yy == 0:
        return 0.0  # a constant feature follows nothing
    return float(np.linalg.norm(y.T @ x) ** 2 / (xx * yy))


@dataclass(kw_only=True)
class SimilarityResult(ProbeResult):
    """CKA of a model's features to a reference model's on the same samples (``dense``: None when the grids
    differ)."""

    global_cka: float
    dense_cka: float | None
    n: int
    grid: list[int] | None


def feature_similarity(model: Any, reference: Any, val_set: SetPaths, *, options: FeatureOptions | None = None,
                       reference_options: FeatureOptions | None = None, dense: bool = True) -> SimilarityResult:
    """:func:`linear_cka` of ``model``'s features to ``reference``'s on ``val_set`` (each with its own
    :class:`~defm_data.eval.features.FeatureOptions`, e.g. its own input size; the feature cache serves both)."""
    a = extract_features(model, val_set, options, dense=dense)
    b = extract_features(reference, val_set, reference_options or options, dense=dense)
    if a.keys != b.keys:
        raise ValueError(f"feature_similarity: the two feature sets hold different samples ({len(a)} and {len(b)})")
    dense_cka, grid = None, None
    if dense and a.dense is not None and b.dense is not None and a.dense.shape[1:3] == b.dense.shape[1:3]:
        grid = list(a.dense.shape[1:3])
        dense_cka = linear_cka(a.dense.reshape(-1, a.dense.shape[-1]), b.dense.reshape(-1, b.dense.shape[-1]))
    return SimilarityResult(global_cka=linear_cka(a.global_feats, b.global_feats), dense_cka=dense_cka, n=len(a),
                            grid=grid, preset=a.meta.get("preset"), cache=[a.cache, b.cache])
