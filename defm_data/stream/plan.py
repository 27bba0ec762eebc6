"""The deterministic epoch plan: global position → (source, draw) → sample, as pure functions.

Nothing here holds per-sample state or replays an RNG; every value is computed from integers
(seed, epoch, position), so a stream resumes at any position in O(1) and any rank or worker can compute its own
share without talking to the others.

* :func:`derive` — 64-bit sub-seeds from (seed, labels...) via BLAKE2b (platform independent).
* :class:`FeistelPermutation` — a keyed bijection of ``[0, n)`` evaluated per index in O(1) memory: a 6-round
  balanced Feistel network over ``2^(2h) >= n`` with a splitmix64 round function and cycle walking. It stands in
  for ``rng.permutation(n)`` (which would need 8 bytes per sample per pass and per process).
* :class:`Schedule` — which source fills each position of an epoch. Source ``s`` with quota ``Q_s`` owns the
  jittered times ``τ_{s,k} = (k + u_{s,k}) / Q_s`` (one per stratum ``[k/Q_s, (k+1)/Q_s)``, ``u`` seeded by
  (seed, epoch, s, k)); positions are these times in increasing order. To evaluate it without materialising an
  epoch, time is cut into ``G`` slices: slice ``g`` holds draws ``k ∈ [⌊g·Q_s/G⌋, ⌊(g+1)·Q_s/G⌋)`` of every
  source, sorted by τ (ties: lower source index). Slice ``g`` starts at position ``Σ_s ⌊g·Q_s/G⌋``. Any window of
  positions therefore holds each source within a few samples of its exact share (measured in tests/benchmarks),
  unlike i.i.d. draws whose error grows as √window.
* :class:`PassOrder` — the order of one pass over a source: a full sample-level permutation (default), a
  "shard order + block" permutation (``block=B``: shards shuffled, then samples permuted inside consecutive
  windows of ``B`` samples — an exact, stateless equivalent of a ``B``-sample shuffle buffer with read locality),
  or the stored order (``shuffle=False``).
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Sequence

import numpy as np

from ..util import hash64

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_M1_INT, _M2_INT, _MASK64 = int(_M1), int(_M2), (1 << 64) - 1
_ROUNDS = 6


def derive(seed: int, *labels: int | str) -> int:
    """A 64-bit seed from ``seed`` and labels; stable across platforms, Python versions and processes."""
    return hash64(repr((int(seed),) + tuple(labels)))


def mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on a uint64 array (wrapping arithmetic)."""
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def mix64_int(x: int) -> int:
    """:func:`mix64` of one value, in Python integers (no numpy scalar: a few times faster for one)."""
    x ^= x >> 30
    x = (x * _M1_INT) & _MASK64
    x ^= x >> 27
    x = (x * _M2_INT) & _MASK64
    return x ^ (x >> 31)


def uniform01(seed: int, labels: np.ndarray) -> np.ndarray:
    """Deterministic float64 in [0, 1) for each uint64 label (53 high bits of mix64)."""
    key = np.uint64(derive(seed, "u"))
    with np.errstate(over="ignore"):
        z = mix64(mix64(np.asarray(labels, dtype=np.uint64) ^ key) + key)
    return (z >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


class FeistelPermutation:
    """A keyed pseudo-random bijection of ``[0, n)``; ``perm(idx)`` maps an int array elementwise."""

    def __init__(self, n: int, key: int):
        if n < 0:
            raise ValueError("FeistelPermutation: n must be >= 0")
        self.n = int(n)
        bits = max(2, (max(self.n, 2) - 1).bit_length())
        self.half = (bits + 1) // 2
        self.mask = np.uint64((1 << self.half) - 1)
        self.keys = [np.uint64(derive(key, "feistel", r)) for r in range(_ROUNDS)]

    def _encrypt(self, x: np.ndarray) -> np.ndarray:
        h = np.uint64(self.half)
        left, right = x >> h, x & self.mask
        for k in self.keys:
            left, right = right, left ^ (mix64(right ^ k) & self.mask)
        return (left << h) | right

    def __call__(self, idx: np.ndarray | Sequence[int]) -> np.ndarray:
        x = np.asarray(idx, dtype=np.int64)
        if x.size and (x.min() < 0 or x.max() >= self.n):
            raise IndexError(f"FeistelPermutation: index outside [0, {self.n})")
        y = self._encrypt(x.astype(np.uint64))
        out_of_range = y >= np.uint64(self.n)
        while out_of_range.any():  # cycle walking: expected < 4 rounds, the domain is < 4n
            y[out_of_range] = self._encrypt(y[out_of_range])
            out_of_range = y >= np.uint64(self.n)
        return y.astype(np.int64)


class PassOrder:
    """Sample ids of one source, in pass order: ``ids(p, q)`` = the q-th sample of pass p (arrays)."""

    def __init__(self, seed: int, source: int, shard_counts: Sequence[int], *, shuffle: bool = True,
                 block: int | None = None, cache: int = 8):
        self.seed, self.source = int(seed), int(source)
        self.counts = np.asarray(shard_counts, dtype=np.int64)
        self.starts = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        self.n = int(self.starts[-1])
        self.shuffle = shuffle
        self.block = int(block) if block else None
        if self.block is not None and self.block < 1:
            raise ValueError("shuffle block must be >= 1 sample")
        self._cache: OrderedDict[tuple, object] = OrderedDict()
        self._cache_size = cache

    def _cached(self, key: tuple, make):
        v = self._cache.get(key)
        if v is None:
            v = make()
            self._cache[key] = v
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return v

    def ids(self, p: int, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.int64)
        if not self.shuffle:
            return q
        if self.block is None:
            perm = self._cached(("g", p), lambda: FeistelPermutation(self.n, derive(self.seed, "pass", self.source, p)))
            return perm(q)  # type: ignore[operator]
        return self._block_ids(p, q)

    def _block_ids(self, p: int, q: np.ndarray) -> np.ndarray:
        # the pass reads shards in a seeded order; x is the position in that concatenation
        def shard_layout():
            rng = np.random.Generator(np.random.PCG64(derive(self.seed, "shards", self.source, p)))
            order = rng.permutation(len(self.counts))
            cum = np.concatenate([[0], np.cumsum(self.counts[order])]).astype(np.int64)
            return order, cum

        order, cum = self._cached(("s", p), shard_layout)
        b = self.block
        x = np.empty_like(q)
        blocks = q // b
        for blk in np.unique(blocks):
            sel = blocks == blk
            lo = int(blk) * b
            size = min(b, self.n - lo)
            perm = self._cached(("b", p, int(blk)), lambda: np.random.Generator(np.random.PCG64(
                derive(self.seed, "block", self.source, p, int(blk)))).permutation(size))
            x[sel] = lo + perm[q[sel] - lo]  # type: ignore[index]
        j = np.searchsorted(cum, x, side="right") - 1
        return self.starts[order[j]] + (x - cum[j])


class Schedule:
    """Source and within-epoch draw index for every position of one epoch (see the module docstring)."""

    def __init__(self, quotas: Sequence[int], seed: int, epoch: int, *, slice_size: int = 4096, cache: int = 4):
        self.q = np.asarray(quotas, dtype=np.int64)
        self.total = int(self.q.sum())
        self.seed = derive(seed, "schedule", epoch)
        self.num_slices = max(1, -(-self.total // slice_size))
        if self.total * self.num_slices >= 1 << 62:  # g·Q_s and t·G below must stay exact in int64
            raise ValueError(f"Schedule: an epoch of {self.total} positions is too large (at most ~1.5e11)")
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache

    def _slice(self, g: int) -> tuple[np.ndarray, np.ndarray]:
        hit = self._cache.get(g)
        if hit is not None:
            self._cache.move_to_end(g)
            return hit
        G = self.num_slices
        lo = g * self.q // G
        hi = (g + 1) * self.q // G
        counts = hi - lo
        src = np.repeat(np.arange(len(self.q), dtype=np.int64), counts)
        k = np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in zip(lo, hi)]) if len(src) else src
        labels = (src.astype(np.uint64) << np.uint64(40)) ^ k.astype(np.uint64)
        tau = (k + uniform01(self.seed, labels)) / self.q[src]
        order = np.lexsort((src, tau))
        out = (src[order], k[order])
        self._cache[g] = out
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return out

    def slice_start(self, g: np.ndarray) -> np.ndarray:
        """First position of slices ``g``: ``P(g) = Σ_s ⌊g·Q_s/G⌋`` (exact integers; ``P(G)`` = the epoch)."""
        g = np.asarray(g, dtype=np.int64)
        return (g[..., None] * self.q // self.num_slices).sum(axis=-1)

    def slice_of(self, t: np.ndarray) -> np.ndarray:
        """The slice holding each position: the largest ``g < G`` with ``P(g) <= t``.

        ``g·E/G − S < P(g) <= g·E/G`` (S sources), so ``⌊t·G/E⌋`` is at most ``1 + S·G/E`` slices short of it:
        a step or two, whatever the epoch's length, and nothing is materialised per slice.
        """
        G = self.num_slices
        g = np.asarray(t, dtype=np.int64) * G // max(self.total, 1)
        while True:
            nxt = np.minimum(g + 1, G - 1)
            step = (nxt > g) & (self.slice_start(nxt) <= t)
            if not step.any():
                return g
            g = np.where(step, nxt, g)

    def locate(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(source, k)`` arrays for global positions in ``[0, total)``; k = the source's k-th draw this epoch."""
        t = np.asarray(positions, dtype=np.int64)
        if t.size and (t.min() < 0 or t.max() >= self.total):
            raise IndexError(f"Schedule: position outside [0, {self.total})")
        g = self.slice_of(t)
        src = np.empty_like(t)
        k = np.empty_like(t)
        for gi in np.unique(g):
            sel = g == gi
            s_src, s_k = self._slice(int(gi))
            off = t[sel] - int(self.slice_start(gi))
            src[sel] = s_src[off]
            k[sel] = s_k[off]
        return src, k


def draws_to_samples(orders: Sequence[PassOrder], quotas: Sequence[int], epoch: int, src: np.ndarray,
                     k: np.ndarray) -> np.ndarray:
    """Sample id within its source for each (source, k) of ``epoch``.

    Draws continue across epochs: the source's draw number ``J = epoch·Q_s + k`` of the run falls in pass
    ``J // N_s`` at position ``J % N_s``, so a large source is swept without replacement over successive epochs
    and a small one restarts with a fresh permutation each time it is exhausted.
    """
    out = np.empty_like(k)
    for s in np.unique(src):
        sel = src == s
        order = orders[int(s)]
        J = np.int64(epoch) * np.int64(quotas[int(s)]) + k[sel]
        p, q = J // order.n, J % order.n
        ids = np.empty_like(q)
        for pi in np.unique(p):
            ps = p == pi
            ids[ps] = order.ids(int(pi), q[ps])
        out[sel] = ids
    return out
