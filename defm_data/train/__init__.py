"""DINOv2-style self-distillation pretraining on depth: config, schedules, meta-architecture, trainer."""
from __future__ import annotations

from typing import Any

__all__ = ["train", "load_config", "SSLMetaArch", "weighted_knn"]


def __getattr__(name: str) -> Any:  # lazy: importing the package does not import torch
    if name == "train":
        from .trainer import train

        return train
    if name == "load_config":
        from .config import load_config

        return load_config
    if name == "SSLMetaArch":
        from .meta_arch import SSLMetaArch

        return SSLMetaArch
    if name == "weighted_knn":
        from .knn_monitor import weighted_knn

        return weighted_knn
    raise AttributeError(f"module 'defm_data.train' has no attribute {name!r}")
