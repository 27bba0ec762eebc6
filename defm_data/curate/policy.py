"""Which of several duplicates is kept: a total order of the rows, best first.

Every policy ends with a seeded hash of the key, so the order is total and the same on every machine and for
every worker count; the seed changes which of two equal rows wins without favouring any source or shard order.

* ``valid_fraction`` (default): the row with more valid pixels first (a frame with fewer holes carries more of
  the scene), then the hash. Rows without a valid fraction come after those with one.
* ``hash``: the hash alone (a uniform choice among duplicates).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import pyarrow as pa

from ..stream.index import key_digests
from ..stream.plan import derive, mix64
from .embeddings import MixtureEmbeddings


def key_hash(keys: pa.Array | pa.ChunkedArray, seed: int, purpose: str = "keep-policy") -> np.ndarray:
    """uint64 seeded hash of every key (vectorised: the stream index's key digest, mixed with the seed and what
    the hash is for, so that two uses of one seed draw independently)."""
    chunked = keys if isinstance(keys, pa.ChunkedArray) else pa.chunked_array([keys])
    digest, _ = key_digests(chunked)
    with np.errstate(over="ignore"):
        return mix64(digest ^ np.uint64(derive(seed, purpose)))


def _valid_fraction_first(emb: MixtureEmbeddings, seed: int) -> np.ndarray:
    vf = np.asarray(emb.valid_fraction, np.float64)
    vf = np.where(np.isfinite(vf), vf, -1.0)
    return np.lexsort((key_hash(emb.keys, seed), -vf))


def _hash_only(emb: MixtureEmbeddings, seed: int) -> np.ndarray:
    return np.argsort(key_hash(emb.keys, seed), kind="stable")


#: policy name -> function giving the rows best first
KEEP_POLICIES: dict[str, Callable[[MixtureEmbeddings, int], np.ndarray]] = {
    "valid_fraction": _valid_fraction_first,
    "hash": _hash_only,
}


def priority(emb: MixtureEmbeddings, policy: str, seed: int) -> np.ndarray:
    """int64 (N,): each row's place in the keep order (0 = kept first among its duplicates)."""
    order = KEEP_POLICIES[policy](emb, seed)
    rank = np.empty(emb.n, np.int64)
    rank[order] = np.arange(emb.n)
    return rank
