"""The embeddings of a whole mixture, one row per sample, as every curation step consumes them.

Rows are in the mixture's order: source by source as the mixture lists them, within a source set by set as its
``path`` lists them, within a set in the order of its ``index.parquet`` (shard order, then stored order). Every
sample of the mixture has a row, also one without a usable embedding: ``status`` says why (``EMBEDDING_STATUS``),
so a selection can give every sample its reason and never misaligns.

Large arrays may be memory-mapped (``vectors`` at 60 M x 384 float16 is 46 GB): consumers read them in slices.
:func:`defm_data.curate.store.load_mixture_embeddings` builds this from an embedding store or imported Parquet; it
writes zeros into the vector of every row whose status is not ``ok`` and fills ``info`` (the embeddings' origin,
the counts by status, keys of the embeddings that are not in the mixture, samples the store could not read).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: ``status`` codes: 0 a usable embedding; the others name why a row has none
EMBEDDING_STATUS = {0: "ok", 1: "no_embedding", 2: "nonfinite_embedding", 3: "zero_embedding"}


@dataclass
class MixtureEmbeddings:
    """``N`` samples of a mixture with ``D``-dimensional embeddings (see the module docstring for the row order)."""

    sources: tuple[str, ...]       # the mixture's source names, in its order
    source_id: np.ndarray          # int32 (N,): index into ``sources``
    keys: "object"                 # pyarrow string Array or ChunkedArray (N,): the sample keys
    vectors: np.ndarray            # (N, D) float16 or float32, possibly np.memmap; rows not assumed normalised
    status: np.ndarray             # uint8 (N,): ``EMBEDDING_STATUS`` codes
    valid_fraction: np.ndarray     # float32 (N,): the set index's valid fraction (NaN where unknown)
    digest: str                    # identity of these embeddings (store manifest digest, or the imported files')
    info: dict[str, Any] = field(default_factory=dict)  # where the rows came from and what was left out

    def __post_init__(self) -> None:
        n = len(self.source_id)
        for name in ("keys", "vectors", "status", "valid_fraction"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"MixtureEmbeddings: {name} has {len(getattr(self, name))} rows, source_id {n}")
        if self.vectors.ndim != 2:
            raise ValueError(f"MixtureEmbeddings: vectors must be (N, D), got shape {self.vectors.shape}")

    def status_counts(self) -> dict[str, int]:
        """How many rows have each status, by name (every name present, zeros included)."""
        counts = np.bincount(np.asarray(self.status, np.uint8), minlength=len(EMBEDDING_STATUS))
        return {name: int(counts[code]) for code, name in EMBEDDING_STATUS.items()}

    @property
    def n(self) -> int:
        return int(len(self.source_id))

    @property
    def dim(self) -> int:
        return int(self.vectors.shape[1])
