"""What a training loop reads: endless batches from the caller's loader, counted, kept off the training RNG.

``build_loader(cfg, rank, world_size)`` returns ``(loader, state_obj)`` (or just ``loader``): ``loader`` yields
collated batches for this rank; ``state_obj`` (the stream, or the loader itself when it has ``state_dict``) has
``state_dict()`` / ``load_state_dict()`` describing the position *after the batches the loop has taken*. On resume
the state is loaded before the first ``iter(loader)``; without a state object the loop fast-forwards by drawing
and discarding the batches it had consumed (exact for deterministic loaders, but slow).
"""
from __future__ import annotations

from typing import Any, Callable, Iterator, Mapping

import torch

from ..errors import DefmError

BuildLoader = Callable[[Mapping[str, Any], int, int], Any]


class EmptyLoaderError(DefmError, RuntimeError):
    """The training data gives not even one batch per epoch (the message names the mixture and the numbers)."""


def no_batches_message(loader: Any) -> str:
    """Why ``loader`` yields no batch, in the stream's own numbers where it is a stream's loader."""
    stream = getattr(loader, "stream", None)
    batch = getattr(loader, "batch_size", None)
    if stream is None or batch is None:
        return "the training loader yields no batches"
    per_rank = stream.epoch_samples // stream.world_size
    return (f"{stream.mixture.origin}: an epoch of {stream.epoch_samples} samples gives rank {stream.rank} of "
            f"{stream.world_size} only {per_rank}, fewer than one batch of {batch}; nothing to train on (raise "
            "epoch_samples or the sources' weights, or lower train.batch_size_global)")


class Batches:
    """Endless batches from the loader (a finite loader is re-iterated), counting what was taken."""

    def __init__(self, loader: Any, consumed: int = 0):
        self.loader = loader
        self.consumed = consumed
        self._it: Iterator[Any] = iter(loader)

    def next(self) -> Any:
        # A DataLoader draws its base seed from torch's global RNG when iteration starts, which is step 0 in a fresh
        # run but the first step after a resume: keep the loader off the training RNG (drop path, masks) entirely.
        with torch.random.fork_rng(devices=[]):
            try:
                b = next(self._it)
            except StopIteration:
                self._it = iter(self.loader)
                try:
                    b = next(self._it)
                except StopIteration:
                    raise EmptyLoaderError(no_batches_message(self.loader)) from None
        self.consumed += 1
        return b


def split_loader(built: Any) -> tuple[Any, Any]:
    """``(loader, state object or None)`` from what ``build_loader`` returned."""
    if isinstance(built, tuple) and len(built) == 2:
        loader, state = built
    else:
        loader, state = built, None
    if state is None and hasattr(loader, "state_dict") and hasattr(loader, "load_state_dict"):
        state = loader
    if state is not None and not (hasattr(state, "state_dict") and hasattr(state, "load_state_dict")):
        raise TypeError("build_loader's state object needs state_dict() and load_state_dict()")
    return loader, state


def open_batches(build_loader: BuildLoader, cfg: Mapping[str, Any], rank: int, world_size: int,
                 loader_state: Any, consumed: int) -> tuple[Batches, Any]:
    """The loader for this rank, positioned after ``consumed`` batches: from its saved state when both exist,
    else by replaying. Returns ``(batches, state object or None)``."""
    loader, state_obj = split_loader(build_loader(cfg, rank, world_size))
    if loader_state is not None and state_obj is not None:
        state_obj.load_state_dict(loader_state)
        return Batches(loader, consumed), state_obj
    batches = Batches(loader, 0)
    for _ in range(consumed):  # no loader state: replay (exact for a deterministic loader)
        batches.next()
    return batches, state_obj
