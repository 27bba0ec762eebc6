"""Finding the mixture row of an embedding by its key, for millions of keys, without a Python dict of them.

The mixture's rows of one group (a source, or one shard of a set) are sorted once by the 64-bit digest of their
key (:func:`defm_data.stream.index.key_digests`, the digest the stream's index keeps per sample); an embedding's key
is looked up by binary search on its digest, and every hit is then confirmed by comparing the keys themselves, so
two keys that share a digest can never be confused (the rare shared digest is resolved by comparing the keys of
its whole run). Memory: 16 bytes per row of the group (digest and row number) while it is looked up.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..stream.index import key_digests
from .store_manifest import StoreError

#: the mixture's keys at the given rows (an Arrow string array in the same order)
KeysAt = Callable[[np.ndarray], pa.Array]


class KeyTable:
    """Rows ``rows`` of the mixture, whose key digests are ``digests`` (``usable`` False: a null or over-long key,
    never matched), ready for lookups. Two rows of the group with the same key are refused (``where`` names it)."""

    def __init__(self, rows: np.ndarray, digests: np.ndarray, usable: np.ndarray, keys_at: KeysAt, where: str):
        rows, digests = np.asarray(rows, np.int64)[usable], np.asarray(digests, np.uint64)[usable]
        order = np.argsort(digests, kind="stable")
        self.digests, self.rows, self.keys_at = digests[order], rows[order], keys_at
        same = np.flatnonzero(self.digests[1:] == self.digests[:-1])
        if same.size:  # equal digests: the same key twice, or (rarely) two keys that share a digest
            a, b = self.keys_at(self.rows[same]), self.keys_at(self.rows[same + 1])
            dup = np.flatnonzero(_equal(a, b))
            if dup.size:
                raise StoreError(f"{where}: the key {a[int(dup[0])].as_py()!r} is in it twice (rows "
                                 f"{int(self.rows[same[dup[0]]])} and {int(self.rows[same[dup[0]] + 1])}); "
                                 "embeddings cannot be aligned with a mixture whose keys repeat within a source")

    def __len__(self) -> int:
        return len(self.rows)

    def lookup(self, keys: pa.Array) -> np.ndarray:
        """The mixture row of each key (int64), -1 where the group has no such key."""
        n = len(keys)
        found = np.full(n, -1, np.int64)
        if n == 0 or len(self.rows) == 0:
            return found
        q, usable = key_digests(keys)
        pos = np.searchsorted(self.digests, q)
        at = np.minimum(pos, len(self.digests) - 1)
        hit = np.flatnonzero(usable & (self.digests[at] == q))
        if not hit.size:
            return found
        cand = self.rows[at[hit]]
        ok = _equal(self.keys_at(cand), keys.take(pa.array(hit)))
        found[hit[ok]] = cand[ok]
        for i in hit[~ok]:  # a digest shared by other keys: compare with every row of its run
            key, p = keys[int(i)].as_py(), int(pos[i])
            while p < len(self.digests) and self.digests[p] == q[i]:
                if self.keys_at(self.rows[p:p + 1])[0].as_py() == key:
                    found[i] = self.rows[p]
                    break
                p += 1
        return found


def _equal(a: pa.Array, b: pa.Array) -> np.ndarray:
    return np.asarray(pc.fill_null(pc.equal(a, b), False).to_numpy(zero_copy_only=False), bool)


__all__ = ["KeyTable"]
