"""Frozen-encoder evaluation: kNN and linear classification probes, a linear segmentation probe, PCA images, a model
benchmark and the RGB-style baseline input.

Modules: :mod:`.features` (encoder protocol, presets, feature cache), :mod:`.knn`, :mod:`.linear`, :mod:`.seg`,
:mod:`.pca`, :mod:`.bench_models`, :mod:`.baselines`. :func:`evaluate_encoder` runs the chosen probes for one model
and returns one table row; :func:`format_eval_table` prints rows side by side (random init vs pretrained vs
distilled, or one model under several presets via :func:`.baselines.compare_presets`).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from .baselines import RgbMinMaxTransform, compare_presets, rgb_minmax
from .features import PRESETS, EncoderAdapter, FeatureSet, SetPaths, as_encoder, extract_features
from .knn import knn_classify, run_knn
from .linear import linear_probe, run_linear
from .seg import confusion_matrix, iou_from_confusion, miou, run_seg

PROBES = ("knn", "linear", "seg")

#: shared by every probe (forwarded to extract_features)
_COMMON = ("preset", "size", "batch_size", "device", "cache_dir", "resample", "limit", "kind")


def evaluate_encoder(model: Any, train_set: SetPaths, val_set: SetPaths, *, name: str = "model",
                     probes: Sequence[str] = PROBES, seg_train: SetPaths | None = None,
                     seg_val: SetPaths | None = None, knn_kwargs: dict[str, Any] | None = None,
                     linear_kwargs: dict[str, Any] | None = None, seg_kwargs: dict[str, Any] | None = None,
                     **common: Any) -> dict[str, Any]:
    """One row ``{"name", "preset", "knn_top1", "knn_top5", "linear_top1", "seg_miou", "details": {...}}``.

    ``common`` (preset, size, batch_size, device, cache_dir, resample, limit, kind) goes to every probe; the seg
    probe uses ``seg_train`` / ``seg_val`` when given, else the classification sets. Probes not run are None.
    """
    bad = [p for p in probes if p not in PROBES]
    if bad:
        raise ValueError(f"unknown probe(s) {bad}; expected some of {PROBES}")
    unknown = set(common) - set(_COMMON)
    if unknown:
        raise TypeError(f"evaluate_encoder: unexpected argument(s) {sorted(unknown)}")
    row: dict[str, Any] = {"name": name, "preset": None, "knn_top1": None, "knn_top5": None, "linear_top1": None,
                           "seg_miou": None, "details": {}}
    if "knn" in probes:
        r = run_knn(model, train_set, val_set, **common, **(knn_kwargs or {}))
        row.update(knn_top1=r["top1"], knn_top5=r["top5"], preset=r["preset"])
        row["details"]["knn"] = r
    if "linear" in probes:
        r = run_linear(model, train_set, val_set, **common, **(linear_kwargs or {}))
        row.update(linear_top1=r["top1"], preset=r["preset"])
        row["details"]["linear"] = r
    if "seg" in probes:
        r = run_seg(model, seg_train or train_set, seg_val or val_set, **common, **(seg_kwargs or {}))
        row.update(seg_miou=r["miou"], preset=r["preset"])
        row["details"]["seg"] = r
    return row


def format_eval_table(rows: Sequence[dict[str, Any]]) -> str:
    """Plain-text table of :func:`evaluate_encoder` rows: Model | Preset | kNN top-1 | kNN top-5 | Linear | mIoU."""
    head = ["Model", "Preset", "kNN top-1", "kNN top-5", "Linear top-1", "Seg mIoU"]
    fields = ("knn_top1", "knn_top5", "linear_top1", "seg_miou")

    def num(v: Any) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

    body = [[str(r.get("name", "")), str(r.get("preset") or "-"), *(num(r.get(f)) for f in fields)] for r in rows]
    widths = [max(len(head[i]), *(len(b[i]) for b in body)) if body else len(head[i]) for i in range(len(head))]

    def line(cells: list[str]) -> str:
        return "  ".join(c.ljust(widths[i]) if i < 2 else c.rjust(widths[i]) for i, c in enumerate(cells))

    return "\n".join([line(head), "  ".join("-" * w for w in widths), *(line(b) for b in body)])


__all__ = [
    "PRESETS", "PROBES", "EncoderAdapter", "FeatureSet", "RgbMinMaxTransform", "as_encoder", "compare_presets",
    "confusion_matrix", "evaluate_encoder", "extract_features", "format_eval_table", "iou_from_confusion",
    "knn_classify", "linear_probe", "miou", "rgb_minmax", "run_knn", "run_linear", "run_seg",
]
