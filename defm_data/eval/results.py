"""Typed results of the evaluation probes (``dataclasses.asdict`` / ``to_dict()`` give the plain-dict form)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass(kw_only=True)
class ProbeResult:
    """What every probe reports besides its score: the preset its inputs used and the feature cache's answer for
    the train and val sets (``hit`` / ``miss`` / ``off`` / ``partial``)."""

    preset: str | None
    cache: list[str]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(kw_only=True)
class KnnProbeResult(ProbeResult):
    top1: float
    top5: float
    k: int
    T: float
    feature: str
    n_train: int
    n_val: int
    num_classes: int


@dataclass(kw_only=True)
class LinearProbeResult(ProbeResult):
    top1: float
    top5: float
    lr: float
    feature: str
    holdout_top1: float
    grid: list[dict[str, Any]]
    epochs: int
    n_train: int
    n_holdout: int
    n_val: int
    num_classes: int


@dataclass(kw_only=True)
class SegProbeResult(ProbeResult):
    miou: float
    pixel_acc: float
    per_class: list[float | None]
    classes: list[str]
    n_pixels: int
    num_classes: int
    ignore_index: int | None
    lr: float
    epochs: int
    n_train: int
    n_val: int


@dataclass(kw_only=True)
class EvalRow:
    """One model's row of the evaluation table (None where a probe did not run)."""

    name: str
    preset: str | None = None
    knn_top1: float | None = None
    knn_top5: float | None = None
    linear_top1: float | None = None
    seg_miou: float | None = None
    #: linear CKA of the model's global / dense features to a teacher's (:mod:`defm_data.eval.similarity`)
    teacher_cka: float | None = None
    teacher_cka_dense: float | None = None
    details: dict[str, ProbeResult] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
