"""DINOv2-style self-distillation pretraining on depth and multi-student distillation, both on one training-run
scaffold (:mod:`.scaffold`: resume, data position, RNG, logging, cadence, checkpoints, export).

Pretraining: :mod:`.config` (the schema), :mod:`.schedules`, :mod:`.param_groups`, :mod:`.meta_arch` (student, EMA
teacher, losses), :mod:`.data` (its loader), :mod:`.trainer` (the task and :func:`train`). Distillation: the
:mod:`.distill` package. Shared: :mod:`.distributed`, :mod:`.state`, :mod:`.batches`, :mod:`.step`,
:mod:`.metrics_log`, :mod:`.checkpoint`, :mod:`.knn_monitor`, :mod:`.summary` (typed results)."""
from __future__ import annotations

import importlib
from typing import Any

# lazy: importing the package does not import torch
_LAZY = {"train": ".trainer", "load_config": ".config", "SSLMetaArch": ".meta_arch", "weighted_knn": ".knn_monitor",
         "distill": ".distill", "load_distill_config": ".distill", "pretrain_loader": ".data"}
__all__ = list(_LAZY)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'defm_data.train' has no attribute {name!r}")
