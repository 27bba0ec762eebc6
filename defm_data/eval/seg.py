"""Linear segmentation probe on frozen dense features, and mIoU with an ignore label.

**Probe.** A linear layer maps each dense feature vector (ViT patch token / CNN F/16 map, see
:mod:`defm_data.eval.features`) to class logits; the (h, w) logit map is upsampled bilinearly
(``align_corners=False``) to the label map's full stored resolution and trained with cross-entropy that skips the
ignore label. The features are first standardised per channel with the train set's mean/std: an affine map folded
into the linear layer (so the probe stays linear), standing in for the frozen BatchNorm of DINOv2's linear head and
making one learning rate fit every encoder. AdamW (weight decay 1e-4), cosine decay to 0, seeded shuffling.

**mIoU** (:func:`confusion_matrix`, :func:`iou_from_confusion`), accumulated over *all* evaluated pixels of the set
(not averaged per image):

* pixels whose ground truth is the ignore label are left out entirely (whatever was predicted there);
* for class c: ``TP = #(gt = c, pred = c)``, ``FP = #(gt != c, pred = c)``, ``FN = #(gt = c, pred != c)``,
  ``IoU_c = TP / (TP + FP + FN)``;
* a class with ``TP + FP + FN = 0`` (neither in the ground truth nor predicted anywhere) has no IoU and is left
  out of the mean; every other class counts, so a class that is predicted but never present scores 0;
* ``mIoU = 100 * mean_c IoU_c``; ``pixel_acc = 100 * sum_c TP / #evaluated pixels``.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .features import FeatureOptions, FeatureSet, SetPaths, extract_features
from .results import SegProbeResult


def confusion_matrix(pred: np.ndarray | torch.Tensor, gt: np.ndarray | torch.Tensor, num_classes: int,
                     ignore_index: int | None = None) -> np.ndarray:
    """(K, K) int64 counts, rows = ground truth, columns = prediction; ignored ground-truth pixels are skipped."""
    p = torch.as_tensor(np.asarray(pred) if isinstance(pred, np.ndarray) else pred).reshape(-1).long().cpu()
    g = torch.as_tensor(np.asarray(gt) if isinstance(gt, np.ndarray) else gt).reshape(-1).long().cpu()
    if p.shape != g.shape:
        raise ValueError(f"confusion_matrix: prediction has {p.numel()} pixels, ground truth {g.numel()}")
    if ignore_index is not None:
        keep = g != ignore_index
        p, g = p[keep], g[keep]
    if g.numel() and (g.min() < 0 or g.max() >= num_classes):
        raise ValueError(f"confusion_matrix: ground-truth label {int(g.max() if g.max() >= num_classes else g.min())}"
                         f" is outside 0..{num_classes - 1} and not the ignore label {ignore_index}")
    if p.numel() and (p.min() < 0 or p.max() >= num_classes):
        raise ValueError(f"confusion_matrix: predicted label outside 0..{num_classes - 1}")
    return torch.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(
        num_classes, num_classes).numpy().astype(np.int64)


def iou_from_confusion(conf: np.ndarray, class_names: Sequence[str] | None = None) -> dict[str, Any]:
    """``{"miou", "pixel_acc", "per_class": [IoU % or None], "classes": names}`` (definitions: module docstring)."""
    conf = np.asarray(conf, dtype=np.int64)
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(axis=0) - tp
    fn = conf.sum(axis=1) - tp
    denom = tp + fp + fn
    per_class = [None if d == 0 else float(100.0 * t / d) for t, d in zip(tp, denom)]
    scored = [v for v in per_class if v is not None]
    total = conf.sum()
    names = list(class_names) if class_names is not None else [str(i) for i in range(conf.shape[0])]
    return {"miou": float(np.mean(scored)) if scored else float("nan"),
            "pixel_acc": 100.0 * float(tp.sum()) / float(total) if total else float("nan"),
            "per_class": per_class, "classes": names, "n_pixels": int(total)}


def miou(pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore_index: int | None = None) -> float:
    """mIoU in percent of one prediction (see the module docstring)."""
    return iou_from_confusion(confusion_matrix(pred, gt, num_classes, ignore_index))["miou"]


class LinearSegHead(nn.Module):
    """Per-channel standardisation (fixed buffers) + linear layer, logits upsampled bilinearly to ``out_size``."""

    def __init__(self, dim: int, num_classes: int, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", mean.reshape(dim).float().clone())
        self.register_buffer("std", std.reshape(dim).float().clone())
        self.linear = nn.Linear(dim, num_classes)

    def forward(self, dense: torch.Tensor, out_size: tuple[int, int]) -> torch.Tensor:
        """(B, h, w, C) features → (B, K, H, W) logits."""
        logits = self.linear((dense - self.mean) / self.std).permute(0, 3, 1, 2)
        return F.interpolate(logits, size=out_size, mode="bilinear", align_corners=False)


def _groups_by_shape(indices: Sequence[int], segs: Sequence[np.ndarray]) -> list[list[int]]:
    """Indices grouped by label-map shape (a batch can only be upsampled to one size), first-seen order."""
    groups: dict[tuple[int, ...], list[int]] = {}
    for i in indices:
        groups.setdefault(tuple(segs[i].shape), []).append(int(i))
    return list(groups.values())


def _channel_stats(dense: np.ndarray, chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    n, c = dense.shape[0], dense.shape[-1]
    s = np.zeros(c, np.float64)
    s2 = np.zeros(c, np.float64)
    count = 0
    for i in range(0, n, chunk):
        x = np.asarray(dense[i:i + chunk], dtype=np.float64).reshape(-1, c)
        s += x.sum(0)
        s2 += (x * x).sum(0)
        count += x.shape[0]
    mean = s / count
    std = np.sqrt(np.maximum(s2 / count - mean * mean, 0.0))
    std = np.where(std > 1e-6, std, 1.0)  # constant channels: leave them unscaled
    return torch.as_tensor(mean, dtype=torch.float32), torch.as_tensor(std, dtype=torch.float32)


def _check_labels(segs: Sequence[np.ndarray], num_classes: int, ignore_index: int | None, what: str) -> None:
    for i, s in enumerate(segs):
        v = np.unique(s)
        if ignore_index is not None:
            v = v[v != ignore_index]
        if v.size and (v.min() < 0 or v.max() >= num_classes):
            raise ValueError(f"{what}: label map {i} holds class {int(v.max())}, outside 0..{num_classes - 1} "
                             f"(ignore label {ignore_index})")


def train_seg_probe(train_dense: np.ndarray, train_seg: Sequence[np.ndarray], val_dense: np.ndarray,
                    val_seg: Sequence[np.ndarray], *, num_classes: int, ignore_index: int | None = None,
                    class_names: Sequence[str] | None = None, lr: float = 1e-2, epochs: int = 20,
                    batch_size: int = 8, weight_decay: float = 1e-4, seed: int = 0,
                    device: str | torch.device = "cpu") -> dict[str, Any]:
    """Fit the linear probe on (train_dense (N, h, w, C), label maps) and score mIoU on the val pair."""
    if len(train_dense) != len(train_seg) or len(val_dense) != len(val_seg):
        raise ValueError("seg probe: dense features and label maps differ in count")
    if len(train_seg) == 0 or len(val_seg) == 0:
        raise ValueError("seg probe: needs at least one train and one validation image")
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise ValueError(f"seg probe: need epochs >= 1, batch_size >= 1, lr > 0 (got {epochs}, {batch_size}, {lr})")
    _check_labels(train_seg, num_classes, ignore_index, "seg probe train set")
    _check_labels(val_seg, num_classes, ignore_index, "seg probe val set")
    ce_ignore = -100 if ignore_index is None else int(ignore_index)
    g = torch.Generator().manual_seed(seed)
    mean, std = _channel_stats(train_dense)
    head = LinearSegHead(train_dense.shape[-1], num_classes, mean, std)
    with torch.no_grad():
        head.linear.weight.copy_(torch.randn(head.linear.weight.shape, generator=g) * 0.01)
        head.linear.bias.zero_()
    head = head.to(device)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=weight_decay)
    n = len(train_seg)
    total = max(1, epochs * math.ceil(n / batch_size))
    step = 0

    def feats(dense: np.ndarray, idx: list[int]) -> torch.Tensor:
        return torch.as_tensor(np.asarray(dense[idx], dtype=np.float32), device=device)

    def labels(segs: Sequence[np.ndarray], idx: list[int]) -> torch.Tensor:
        return torch.as_tensor(np.stack([np.asarray(segs[i], dtype=np.int64) for i in idx]), device=device)

    head.train()
    for _ in range(epochs):
        order = torch.randperm(n, generator=g).tolist()
        for s in range(0, n, batch_size):
            batch = order[s:s + batch_size]
            loss_sum = torch.zeros((), device=device)
            n_pix = 0
            for grp in _groups_by_shape(batch, train_seg):
                y = labels(train_seg, grp)
                logits = head(feats(train_dense, grp), tuple(y.shape[-2:]))
                loss_sum = loss_sum + F.cross_entropy(logits, y, ignore_index=ce_ignore, reduction="sum")
                n_pix += int((y != ce_ignore).sum())
            for group in opt.param_groups:
                group["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * step / total))
            step += 1
            if n_pix == 0:
                continue  # a batch of fully ignored maps teaches nothing
            opt.zero_grad(set_to_none=True)
            (loss_sum / n_pix).backward()
            opt.step()
    head.eval()
    conf = np.zeros((num_classes, num_classes), np.int64)
    with torch.no_grad():
        for s in range(0, len(val_seg), batch_size):
            for grp in _groups_by_shape(range(s, min(s + batch_size, len(val_seg))), val_seg):
                y = labels(val_seg, grp)
                pred = head(feats(val_dense, grp), tuple(y.shape[-2:])).argmax(dim=1)
                conf += confusion_matrix(pred, y, num_classes, ignore_index)
    out = iou_from_confusion(conf, class_names)
    return {**out, "num_classes": num_classes, "ignore_index": ignore_index, "lr": lr, "epochs": epochs,
            "n_train": n, "n_val": len(val_seg)}


def _seg_info(fs: FeatureSet, what: str) -> tuple[list[np.ndarray], list[str] | None, int | None]:
    if fs.seg is None:
        raise ValueError(f"{fs.meta.get('set_path', what)}: the {what} set has no per-pixel label maps "
                         "(<key>.seg.zst members); the segmentation probe needs them")
    return fs.seg, fs.seg_classes, fs.seg_ignore


def run_seg(model: Any, train_set: SetPaths, val_set: SetPaths, *, lr: float = 1e-2, epochs: int = 20, seed: int = 0,
            train_batch_size: int = 8, num_classes: int | None = None, ignore_index: int | None = None,
            options: FeatureOptions | None = None, **feature_options: Any) -> SegProbeResult:
    """Linear segmentation probe: train on ``train_set``'s label maps, mIoU on ``val_set``'s.

    ``num_classes`` / ``ignore_index`` default to the sets' ``meta["seg"]`` (``classes`` list, ``ignore``);
    ``options`` / ``feature_options``: :class:`~defm_data.eval.features.FeatureOptions`.
    """
    opts = FeatureOptions.of(options, **feature_options)
    tr = extract_features(model, train_set, opts, dense=True)
    va = extract_features(model, val_set, opts, dense=True)
    tr_seg, tr_classes, tr_ignore = _seg_info(tr, "train")
    va_seg, va_classes, va_ignore = _seg_info(va, "val")
    if tr_classes != va_classes or tr_ignore != va_ignore:
        raise ValueError(f"seg probe: train and val sets disagree on classes/ignore label "
                         f"({tr_classes}/{tr_ignore} vs {va_classes}/{va_ignore})")
    ign = tr_ignore if ignore_index is None else ignore_index
    if num_classes is None:
        if tr_classes:
            num_classes = len(tr_classes)
        else:
            vals = np.unique(np.concatenate([np.unique(s) for s in tr_seg]))
            num_classes = int(vals[vals != ign].max()) + 1 if (vals != ign).any() else 1
    assert tr.dense is not None and va.dense is not None
    res = train_seg_probe(tr.dense, tr_seg, va.dense, va_seg, num_classes=num_classes, ignore_index=ign,
                          class_names=tr_classes, lr=lr, epochs=epochs, batch_size=train_batch_size, seed=seed,
                          device=opts.device)
    return SegProbeResult(**res, preset=tr.meta.get("preset"), cache=[tr.cache, va.cache])
