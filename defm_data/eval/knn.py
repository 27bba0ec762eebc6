"""DINO's weighted kNN classifier on frozen (cached) features: top-1 / top-5 in percent.

For each validation embedding the ``k`` most cosine-similar train embeddings (both L2-normalised) vote for their
class with weight ``exp(similarity / T)``; the classes are ranked by their summed votes (DINO, Caron et al. 2021,
``eval_knn.py``; defaults k = 20, T = 0.07). The classifier is
:func:`weighted_knn` (the trainers' kNN monitors use it too); :func:`knn_classify` adds numpy inputs and checks,
:func:`run_knn` the set-level entry point.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .features import FEATURES, FeatureOptions, SetPaths, labelled_features
from .results import KnnProbeResult


@torch.no_grad()
def knn_predictions(train_feats: torch.Tensor, train_labels: torch.Tensor, val_feats: torch.Tensor, k: int = 20,
                    T: float = 0.07, num_classes: int | None = None, chunk: int = 1024) -> torch.Tensor:
    """DINO's weighted kNN vote: the ``min(5, C)`` best classes of each validation feature, best first, (n, 5).
    Features are L2-normalised here."""
    if train_feats.shape[0] == 0 or val_feats.shape[0] == 0:
        raise ValueError("weighted_knn needs at least one train and one validation embedding")
    if train_feats.shape[0] != train_labels.shape[0]:
        raise ValueError("weighted_knn: features and labels differ in length")
    train = F.normalize(train_feats.float(), dim=1)
    val = F.normalize(val_feats.float(), dim=1)
    train_labels = train_labels.long()
    c = int(num_classes if num_classes is not None else int(train_labels.max()) + 1)
    k = min(k, train.shape[0])
    preds = []
    for s in range(0, val.shape[0], chunk):
        sim, idx = (val[s:s + chunk] @ train.t()).topk(k, dim=1)  # (b, k)
        votes = F.one_hot(train_labels[idx], c).float() * (sim / T).exp().unsqueeze(-1)  # (b, k, C)
        preds.append(votes.sum(dim=1).topk(min(5, c), dim=1).indices)
    return torch.cat(preds)


def weighted_knn(train_feats: torch.Tensor, train_labels: torch.Tensor, val_feats: torch.Tensor,
                 val_labels: torch.Tensor, k: int = 20, T: float = 0.07, num_classes: int | None = None,
                 chunk: int = 1024) -> dict[str, float]:
    """DINO's weighted kNN classifier. Features are L2-normalised here; returns ``{"top1", "top5"}`` in %."""
    if val_feats.shape[0] != val_labels.shape[0]:
        raise ValueError("weighted_knn: features and labels differ in length")
    val_labels = val_labels.long()
    c = int(num_classes if num_classes is not None else int(max(train_labels.max(), val_labels.max())) + 1)
    pred = knn_predictions(train_feats, train_labels, val_feats, k, T, c, chunk)
    hit = pred == val_labels.unsqueeze(1)
    n = val_feats.shape[0]
    return {"top1": 100.0 * int(hit[:, 0].sum()) / n, "top5": 100.0 * int(hit.any(dim=1).sum()) / n}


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
            feature: str = "global", options: FeatureOptions | None = None, **feature_options: Any) -> KnnProbeResult:
    """Weighted kNN of ``val_set`` against ``train_set`` with ``model``'s frozen features.

    ``feature``: ``global`` (cls token / pooled C5, the paper's kNN), ``pooled`` or ``global+pooled``.
    ``options`` / ``feature_options``: :class:`~defm_data.eval.features.FeatureOptions`.
    """
    if feature not in FEATURES:
        raise ValueError(f"unknown feature {feature!r}; expected one of {FEATURES}")
    tr, va, num_classes = labelled_features(model, train_set, val_set, FeatureOptions.of(options, **feature_options))
    res = knn_classify(tr.select(feature), tr.labels, va.select(feature), va.labels, k=k, T=T,
                       num_classes=num_classes)
    return KnnProbeResult(top1=res["top1"], top5=res["top5"], k=int(min(k, len(tr))), T=float(T), feature=feature,
                          n_train=len(tr), n_val=len(va), num_classes=num_classes, preset=tr.meta.get("preset"),
                          cache=[tr.cache, va.cache])
