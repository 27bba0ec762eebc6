"""DINOv2-style self-distillation pretraining on depth (config, schedules, meta-architecture, trainer) and the
multi-student distillation loop."""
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
