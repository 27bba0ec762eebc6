"""The streaming loader: weighted mixtures of converted sets, split over ranks and workers, exactly resumable.

Semantics: docs/loader.md. Entry points: :class:`MixtureStream` (a torch IterableDataset), :class:`StreamLoader`
(a DataLoader that keeps the stream's state in step with the training loop), :func:`load_mixture`.
"""
from __future__ import annotations

from .dataset import ERROR_REASONS, MixtureStream, StreamError, StreamLoader, dist_info
from .mixture import MixtureConfig, MixtureError, SourceConfig, compute_quotas, largest_remainder, load_mixture
from .plan import FeistelPermutation, PassOrder, Schedule

__all__ = ["MixtureStream", "StreamLoader", "StreamError", "ERROR_REASONS", "dist_info", "MixtureConfig",
           "MixtureError", "SourceConfig", "compute_quotas", "largest_remainder", "load_mixture",
           "FeistelPermutation", "PassOrder", "Schedule"]
