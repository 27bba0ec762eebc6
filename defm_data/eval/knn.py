"""DINO's weighted kNN classifier on frozen (cached) features: top-1 / top-5 in percent.

For each validation embedding the ``k`` most cosine-similar train embeddings (both L2-normalised) vote for their
class with weight ``exp(similarity / T)``; the classes are ranked by their summed votes (DINO, Caron et al. 2021,
``eval_knn.py``; defaults k = 20, T = 0.07). The classifier itself is
:func:`defm_data.train.knn_monitor.weighted_knn` (shared with the trainer's monitor); this module adds numpy
inputs, checks and the set-level entry point :func:`run_knn`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..train.knn_monitor import weighted_knn
from .features import DEFAULT_SIZE, FEATURES, SetPaths, extract_features


def knn_classify(train_feats: np.ndarray | torch.Tensor, train_labels: np.ndarray | torch.Tensor,
                 val_feats: np.ndarray | torch.Tensor, val_labels: np.ndarray | torch.Tensor, *, k: int = 20,
                 T: float = 0.07, num_classes: int | None = None) -> dict[str, float]:
    """``{"top1", "top5"}`` in percent; ``num_classes`` defaults to 1 + the largest label seen."""
    if k < 1:
        raise ValueError(f"kNN: k must be >= 1, got {k}")
    if not T > 0:
        raise ValueError(f"kNN: temperature T must be > 0, got {T}")
    tf = torch.as_tensor(np.asarray(train_feats, dtype=np.float32))
    vf = torch.as_tensor(np.asarray(val_feats, dtype=np.float32))
    tl = torch.as_tensor(np.asarray(train_labels, dtype=np.int64))
    vl = torch.as_tensor(np.asarray(val_labels, dtype=np.int64))
    if tf.ndim != 2 or vf.ndim != 2 or tf.shape[1] != vf.shape[1]:
        raise ValueError(f"kNN: features must be (N, D) with the same D, got {tuple(tf.shape)} and {tuple(vf.shape)}")
    if (tl < 0).any() or (vl < 0).any():
        raise ValueError("kNN: labels must be >= 0")
    return weighted_knn(tf, tl, vf, vl, k=k, T=T, num_classes=num_classes)


def run_knn(model: Any, train_set: SetPaths, val_set: SetPaths, *, k: int = 20, T: float = 0.07,
            preset: Any = None, size: int | Sequence[int] = DEFAULT_SIZE, feature: str = "global",
            batch_size: int = 32, device: str | torch.device = "cpu", cache_dir: str | Path | None = None,
            resample: str = "nearest", limit: int | None = None, kind: str = "auto") -> dict[str, Any]:
    """Weighted kNN of ``val_set`` against ``train_set`` with ``model``'s frozen features.

    ``feature``: ``global`` (cls token / pooled C5, the paper's kNN), ``pooled`` or ``global+pooled``.
    Returns ``{"top1", "top5", "k", "T", "feature", "n_train", "n_val", "num_classes", "cache"}``.
    """
    if feature not in FEATURES:
        raise ValueError(f"unknown feature {feature!r}; expected one of {FEATURES}")
    common = dict(preset=preset, size=size, batch_size=batch_size, device=device, cache_dir=cache_dir,
                  resample=resample, limit=limit, kind=kind)
    tr = extract_features(model, train_set, **common)
    va = extract_features(model, val_set, **common)
    ytr, yva = tr.class_labels(), va.class_labels()
    num_classes = int(max(ytr.max(), yva.max())) + 1
    res = knn_classify(tr.select(feature), ytr, va.select(feature), yva, k=k, T=T, num_classes=num_classes)
    return {**res, "k": int(min(k, len(tr))), "T": float(T), "feature": feature, "n_train": len(tr), "n_val": len(va),
            "num_classes": num_classes, "preset": tr.meta.get("preset"), "cache": [tr.cache, va.cache]}
