"""The streaming loader: weighted mixtures of converted sets, split over ranks and workers, exactly resumable.

Semantics: docs/loader.md. Entry points: :class:`MixtureStream` (a torch IterableDataset), :class:`StreamLoader`
(a DataLoader that keeps the stream's state in step with the training loop), :func:`load_mixture`.
"""
from __future__ import annotations

from typing import Any

from .mixture import MixtureConfig, MixtureError, SourceConfig, compute_quotas, largest_remainder, load_mixture
from .plan import FeistelPermutation, PassOrder, Schedule

#: the loader itself needs torch: imported when first used, so that reading a mixture or an index does not
_DATASET_NAMES = ("ERROR_REASONS", "MixtureStream", "StreamError", "StreamLoader", "dist_info")


def __getattr__(name: str) -> Any:
    if name in _DATASET_NAMES:
        from . import dataset

        return getattr(dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["MixtureStream", "StreamLoader", "StreamError", "ERROR_REASONS", "dist_info", "MixtureConfig",
           "MixtureError", "SourceConfig", "compute_quotas", "largest_remainder", "load_mixture",
           "FeistelPermutation", "PassOrder", "Schedule"]
