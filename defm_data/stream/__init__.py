"""The streaming loader: weighted mixtures of converted sets, split over ranks and workers, exactly resumable.

Semantics: docs/loader.md. Entry points: :class:`MixtureStream` (a torch IterableDataset), :class:`StreamLoader`
(a DataLoader that keeps the stream's state in step with the training loop), :func:`load_mixture`.

The names are imported when first used: a command that needs only a mixture or a source's index (``stats``,
``verify``) does not pay for importing torch.
"""
from __future__ import annotations

import importlib
from typing import Any

_WHERE = {**dict.fromkeys(("ERROR_REASONS", "MixtureStream", "StreamError", "StreamLoader", "dist_info"), "dataset"),
          **dict.fromkeys(("MixtureConfig", "MixtureError", "SourceConfig", "compute_quotas", "largest_remainder",
                           "load_mixture"), "mixture"),
          **dict.fromkeys(("FeistelPermutation", "PassOrder", "Schedule"), "plan")}

__all__ = ["MixtureStream", "StreamLoader", "StreamError", "ERROR_REASONS", "dist_info", "MixtureConfig",
           "MixtureError", "SourceConfig", "compute_quotas", "largest_remainder", "load_mixture",
           "FeistelPermutation", "PassOrder", "Schedule"]


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
