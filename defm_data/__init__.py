"""defm-data: curated metric-depth shards, a streaming loader and DeFM-style training.

The package imports lazily: ``import defm_data`` costs nothing until a name is used, so converter workers and
the CLI start fast and torch is imported only where it is needed.
"""
from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "iter_samples": ("defm_data.sets.reader", "iter_samples"),
    "iter_shard": ("defm_data.sets.reader", "iter_shard"),
    "ReadErrors": ("defm_data.sets.reader", "ReadErrors"),
    "DepthSample": ("defm_data.format.sample", "DepthSample"),
    "Intrinsics": ("defm_data.format.sample", "Intrinsics"),
    "load_manifest": ("defm_data.format.manifest", "load_manifest"),
    "MixtureStream": ("defm_data.stream", "MixtureStream"),
    "log1p3": ("defm_data.data.transforms", "log1p3"),
    "load_encoder": ("defm_data.models.loading", "load_encoder"),
    "keep_freed_memory": ("defm_data.malloc", "keep_freed_memory"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        value = getattr(importlib.import_module(mod), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'defm_data' has no attribute {name!r}")
