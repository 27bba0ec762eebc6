"""kNN monitor: embed a labelled set with the teacher backbone's cls token and score DINO's weighted kNN
(:func:`defm_data.eval.knn.weighted_knn`, the evaluation's classifier).

``knn_data`` for :class:`KnnMonitor` is a mapping ``{"train": X, "val": Y}`` where each of X, Y is either a pair
``(images (N, 3, H, W) float tensor, labels (N,) int tensor)`` or an iterable of such pairs (batches), already
normalised the way the model's input is (e.g. with :func:`defm_data.data.transforms.log1p3`) at a size that is a
multiple of the patch size.
"""
from __future__ import annotations

from typing import Any, Iterable, Mapping

import torch
from torch import nn

from ..eval.knn import weighted_knn

__all__ = ["KnnMonitor", "embed", "weighted_knn"]


def _batches(data: Any, batch_size: int) -> Iterable[tuple[torch.Tensor, torch.Tensor]]:
    if isinstance(data, (tuple, list)) and len(data) == 2 and isinstance(data[0], torch.Tensor):
        x, y = data
        for s in range(0, x.shape[0], batch_size):
            yield x[s:s + batch_size], y[s:s + batch_size]
    else:
        for x, y in data:
            yield x, y


@torch.no_grad()
def embed(backbone: nn.Module, data: Any, *, device: torch.device, batch_size: int = 256,
          autocast: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, D) cls embeddings (fp32, CPU) and (N,) labels of ``data``."""
    feats, labels = [], []
    was_training = backbone.training
    backbone.eval()
    try:
        for x, y in _batches(data, batch_size):
            if autocast is not None:
                with autocast():
                    f = backbone(x.to(device))
            else:
                f = backbone(x.to(device))
            feats.append(f.float().cpu())
            labels.append(torch.as_tensor(y).long().cpu())
    finally:
        backbone.train(was_training)
    if not feats:
        raise ValueError("kNN monitor: an empty data set")
    return torch.cat(feats), torch.cat(labels)


class KnnMonitor:
    def __init__(self, data: Mapping[str, Any], *, k: int = 20, T: float = 0.07, batch_size: int = 256,
                 num_classes: int | None = None):
        if "train" not in data or "val" not in data:
            raise ValueError("knn_data must be a mapping with 'train' and 'val' entries")
        self.data, self.k, self.T, self.batch_size, self.num_classes = data, k, T, batch_size, num_classes

    def __call__(self, backbone: nn.Module, *, device: torch.device, autocast: Any = None) -> dict[str, float]:
        tr_f, tr_y = embed(backbone, self.data["train"], device=device, batch_size=self.batch_size, autocast=autocast)
        va_f, va_y = embed(backbone, self.data["val"], device=device, batch_size=self.batch_size, autocast=autocast)
        r = weighted_knn(tr_f, tr_y, va_f, va_y, k=self.k, T=self.T, num_classes=self.num_classes)
        return {"knn_top1": r["top1"], "knn_top5": r["top5"]}
