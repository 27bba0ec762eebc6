"""``defm-data stats``: exact per-channel mean/std of the log1p3 input over a set or a mixture, plus histograms.

What is measured: every pixel of ``log1p3(depth, preset, normalize=False)`` — the (3, H, W) float32 image exactly
as the model sees it before normalisation, holes included with whatever value the preset gives them (0 in every
channel for ``paper``; for ``defm`` a hole is 0 in the log channels and pins the min-max channel's minimum).
Std is the population std (divide by n).

Exactness: float64 two-pass (mean, then Σ(x − mean)²) over a batch of frames; batches and shards are combined
with Chan et al.'s pairwise update of (n, mean, M2), which is exact in exact arithmetic and numerically stable in
float64, so the result agrees with a float64 two-pass over all pixels to ~1e-12 relative. Frames stored as uint16
codes or float16 are not transformed pixel by pixel: the transform is evaluated once per distinct stored value and
weighted by the value's count (see :class:`PartialBuilder` for why that is exact), which costs about what decoding
the frame does.

Two ways to combine sources (both written to stats.json; ``mode`` picks the top-level ``mean``/``std``):

* ``pixels`` — over all pixels of all samples of all sources, each stored sample once (the data as stored);
* ``weighted`` — the pixel distribution of a streamed epoch: source ``s`` enters with weight ``Q_s / E`` (its
  share of the epoch's samples under the mixture's quotas), as a mixture of distributions:
  ``mean = Σ π_s μ_s``, ``var = Σ π_s (σ_s² + (μ_s − mean)²)``. Sources are weighted per sample, not per pixel,
  because multi-crop resizes every sample to the same crop sizes.

Parallel and resumable: the unit of work is one shard, a task of a pass (:mod:`.passes`). Its partial (n, mean,
M2, histograms, error counts) is written to ``<set>/.stats/<preset>/<shard>.json`` as it comes in, keyed by the
shard's sha256 and a fingerprint of the transform's output on a probe image, so a rerun — or another mixture using
the same sets — reuses it, and an interrupted run redoes only unfinished shards. Where a set folder is read-only,
partials go under ``<out folder>/.stats-cache``. ``workers=N`` runs shards in this process and up to N − 1 workers
(:mod:`defm_data.parallel`), fewer when there is too little work for them to pay off (:func:`processes_for`);
``executor="ray"`` runs them as Ray tasks; ``part="i/N"`` computes one slice, and the part that completes the
partials writes stats.json.
"""
from __future__ import annotations

import hashlib
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from .. import storage
from ..errors import DefmError
from ..format.bounded import ParseError, load_json
from ..format.codec import stored_to_metres
from ..format.manifest import atomic_write_json, load_manifest
from ..format.sample import COUNTABLE, count_values
from ..parallel import compute_threads, usable_cpus
from ..util import atomic_path
from .passes import PassOptions, run_pass

log = logging.getLogger("defm_data.sets.stats")

STATS_VERSION = 2
MODES = ("pixels", "weighted")
HIST_BINS = 64
HIST_RANGE = (0.01, 1000.0)  # metres, log-spaced
VF_BINS = 20
_BATCH = 8


# ------------------------------------------------------------------------------------------------- accumulators

@dataclass
class Moments:
    """Mergeable per-channel (n, mean, M2) in float64 (Chan et al. 1979)."""

    n: int
    mean: np.ndarray
    m2: np.ndarray

    @classmethod
    def empty(cls, channels: int = 3) -> "Moments":
        return cls(0, np.zeros(channels), np.zeros(channels))

    @classmethod
    def of(cls, x: np.ndarray) -> "Moments":
        """Two-pass float64 moments of a (C, ...) array, per channel."""
        flat = np.asarray(x).reshape(x.shape[0], -1).astype(np.float64)
        mean = flat.mean(axis=1)
        d = flat - mean[:, None]
        return cls(flat.shape[1], mean, np.einsum("ij,ij->i", d, d))

    def merge(self, o: "Moments") -> "Moments":
        if o.n == 0:
            return self
        if self.n == 0:
            return o
        n = self.n + o.n
        delta = o.mean - self.mean
        return Moments(n, self.mean + delta * (o.n / n), self.m2 + o.m2 + delta * delta * (self.n * o.n / n))

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / self.n) if self.n else np.full_like(self.m2, np.nan)

    def to_json(self) -> dict[str, Any]:
        return {"n": int(self.n), "mean": [float(v) for v in self.mean], "m2": [float(v) for v in self.m2]}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Moments":
        return cls(int(d["n"]), np.asarray(d["mean"], dtype=np.float64), np.asarray(d["m2"], dtype=np.float64))


def mixture_moments(parts: list[tuple[float, Moments]]) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) of a mixture of distributions with weights π (normalised here)."""
    parts = [(w, m) for w, m in parts if w > 0 and m.n > 0]
    if not parts:
        return np.full(3, np.nan), np.full(3, np.nan)
    tot = sum(w for w, _ in parts)
    mean = sum((w / tot) * m.mean for w, m in parts)
    var = sum((w / tot) * (m.m2 / m.n + (m.mean - mean) ** 2) for w, m in parts)
    return np.asarray(mean), np.sqrt(np.asarray(var))


def hist_edges() -> np.ndarray:
    return np.logspace(math.log10(HIST_RANGE[0]), math.log10(HIST_RANGE[1]), HIST_BINS + 1)


@dataclass
class Partial:
    """Everything one shard contributes; merging partials is exact (integers + Chan moments)."""

    moments: Moments
    samples: int
    depth_hist: np.ndarray  # HIST_BINS counts of valid depth, log-spaced over HIST_RANGE
    below: int  # valid depth < HIST_RANGE[0]
    above: int  # valid depth >= HIST_RANGE[1]
    invalid: int  # pixels with depth 0
    vf_hist: np.ndarray  # VF_BINS counts of per-sample valid fraction
    vf_sum: float
    errors: dict[str, int]

    @classmethod
    def empty(cls) -> "Partial":
        return cls(Moments.empty(), 0, np.zeros(HIST_BINS, np.int64), 0, 0, 0, np.zeros(VF_BINS, np.int64), 0.0, {})

    def merge(self, o: "Partial") -> "Partial":
        err = dict(self.errors)
        for k, v in o.errors.items():
            err[k] = err.get(k, 0) + v
        return Partial(self.moments.merge(o.moments), self.samples + o.samples, self.depth_hist + o.depth_hist,
                       self.below + o.below, self.above + o.above, self.invalid + o.invalid,
                       self.vf_hist + o.vf_hist, self.vf_sum + o.vf_sum, err)

    def to_json(self) -> dict[str, Any]:
        return {"moments": self.moments.to_json(), "samples": self.samples, "depth_hist": self.depth_hist.tolist(),
                "below": self.below, "above": self.above, "invalid": self.invalid, "vf_hist": self.vf_hist.tolist(),
                "vf_sum": self.vf_sum, "errors": self.errors}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "Partial":
        return cls(Moments.from_json(d["moments"]), int(d["samples"]), np.asarray(d["depth_hist"], np.int64),
                   int(d["below"]), int(d["above"]), int(d["invalid"]), np.asarray(d["vf_hist"], np.int64),
                   float(d["vf_sum"]), dict(d["errors"]))


# ------------------------------------------------------------------------------------------------- one shard

def _transform(preset: str) -> Callable[[np.ndarray], np.ndarray]:
    from ..data.transforms import log1p3

    return lambda depth: np.asarray(log1p3(depth, preset, normalize=False))


def transform_fingerprint(preset: str) -> str:
    """Hash of the transform's output on a fixed probe (holes, near and far depth): changes when the math does."""
    probe = np.array([[0.0, 0.05, 0.5, 1.0], [2.0, 0.0, 7.5, 10.0], [33.0, 99.0, 150.0, 0.0]], dtype=np.float32)
    out = np.ascontiguousarray(_transform(preset)(probe), dtype=np.float32)
    return hashlib.sha256(f"{preset}:{out.shape}".encode() + out.tobytes()).hexdigest()[:16]


class PartialBuilder:
    """Accumulates one shard's :class:`Partial`, frame by frame, in the shard's order.

    Frames stored as uint16 codes or float16 (every integer source, and floats by default) are not transformed
    pixel by pixel: a frame's histogram of stored values says how often each value occurs, and the transform is
    evaluated once per distinct value. That is exact, because every channel of both presets is a function of the
    pixel's stored value and of per-image quantities that depend only on *which* values occur (the min-max
    channel's minimum and maximum, over valid pixels for ``paper`` and over all pixels for ``defm``): the transform
    of a 1 × K image of the K distinct values, holes included, gives each value the float32 channel values it has in
    the full frame. Moments are then float64 two-pass sums weighted by the counts. float32 storage (up to 2**32
    values) takes the direct path: transform every pixel, two-pass moments over the pixels.
    """

    #: frames whose distinct values are transformed in one call (amortises the call over small arrays)
    BATCH = 32

    def __init__(self, preset: str):
        self._transform = _transform(preset)
        self.partial = Partial.empty()
        self._pending: list[tuple[np.ndarray, np.ndarray, int]] = []  # (metres of distinct values, counts, size)
        # the depth histogram needs only the shard's total count of each stored value, per stored decode:
        # (values of each frame, their counts, storage, dtype)
        self._value_counts: dict[tuple, tuple[list, list, dict[str, Any], np.dtype]] = {}

    def add_stored(self, arr: np.ndarray, meta: dict[str, Any]) -> None:
        """One frame as stored (``iter_shard(..., stored=True)``) and its record."""
        storage = meta["storage"]
        counted = count_values(arr, _stored_range(arr.dtype, meta))
        if counted is None:
            self.add_metres(stored_to_metres(arr, storage))
            return
        values, counts = counted
        self._pending.append((stored_to_metres(values, storage), counts, arr.size))
        decode = (arr.dtype.str, storage.get("divisor"))
        seen = self._value_counts.get(decode)
        if seen is None:
            seen = self._value_counts[decode] = ([], [], storage, arr.dtype)
        seen[0].append(values)
        seen[1].append(counts)
        if len(self._pending) >= self.BATCH:
            self._flush()

    def add_metres(self, depth: np.ndarray) -> None:
        """One frame in float32 metres (0 = invalid), transformed pixel by pixel."""
        self._flush()
        d = np.asarray(depth, dtype=np.float32)
        valid = d > 0
        h, below, above = _depth_hist(d[valid].astype(np.float64))
        nv = int(np.count_nonzero(valid))
        self._add(Moments.of(self._transform(d)), [nv], [d.size], h, below, above)

    def finish(self) -> Partial:
        self._flush()
        for values, counts, decoding, dtype in self._value_counts.values():
            total = np.bincount(np.concatenate(values).view(COUNTABLE[dtype]), weights=np.concatenate(counts),
                                minlength=1 << (8 * dtype.itemsize))  # float64 counts: exact below 2**53
            present = np.flatnonzero(total)
            metres = stored_to_metres(present.astype(COUNTABLE[dtype]).view(dtype), decoding)
            valid = metres > 0
            self._add(Moments.empty(), [], [], *_depth_hist(metres[valid].astype(np.float64),
                                                            total[present][valid].astype(np.int64)))
        self._value_counts.clear()
        return self.partial

    def _flush(self) -> None:
        """Transform the pending frames' distinct values in one call; their moments in one weighted two-pass."""
        if not self._pending:
            return
        batch, self._pending = self._pending, []
        width = max(len(v) for v, _, _ in batch)
        values = np.empty((len(batch), 1, width), np.float32)
        weights = np.zeros((len(batch), width), np.float64)
        for i, (v, c, _) in enumerate(batch):
            values[i, 0, :len(v)] = v
            values[i, 0, len(v):] = v[0]  # padding repeats a present value (count 0): min and max are unchanged
            weights[i, :len(v)] = c
        x = self._transform(values).reshape(len(batch), 3, width).astype(np.float64)  # (B, 3, K)
        sizes = [size for _, _, size in batch]
        n = sum(sizes)
        mean = np.einsum("bck,bk->c", x, weights) / n
        dev = x - mean[None, :, None]
        m2 = np.einsum("bck,bck,bk->c", dev, dev, weights)
        holes = np.einsum("bk,bk->b", weights, values[:, 0, :] <= 0)  # the reader's holes decode to 0 (exact)
        valid = [size - int(h) for size, h in zip(sizes, holes)]
        self._add(Moments(n, mean, m2), valid, sizes, np.zeros(HIST_BINS, np.int64), 0, 0)

    def _add(self, m: Moments, valid: list[int], sizes: list[int], hist: np.ndarray, below: int, above: int) -> None:
        """Merge moments, frames (valid and total pixel counts, in shard order) and depth-histogram counts."""
        p = self.partial
        vf_hist = p.vf_hist.copy()
        vf_sum = p.vf_sum
        for nv, size in zip(valid, sizes):
            vf = nv / size
            vf_hist[min(int(vf * VF_BINS), VF_BINS - 1)] += 1
            vf_sum += vf
        self.partial = Partial(p.moments.merge(m), p.samples + len(sizes), p.depth_hist + hist, p.below + below,
                               p.above + above, p.invalid + sum(sizes) - sum(valid), vf_hist, vf_sum, p.errors)


def _stored_range(dtype: np.dtype, meta: dict[str, Any]) -> tuple[int, int] | None:
    """The stored values a frame spans according to its record's summary (holes are 0), as bit patterns: a guess
    for :func:`~defm_data.format.sample.count_values`, which checks it."""
    try:
        vf, d_min, d_max = float(meta["valid_fraction"]), float(meta["depth_min"]), float(meta["depth_max"])
        if dtype.kind == "u":
            div = float(meta["storage"]["divisor"])
            lo, hi = round(d_min * div), round(d_max * div)
        else:
            lo, hi = (int(np.float16(v).view(np.uint16)) for v in (d_min, d_max))
        return (0 if vf < 1.0 else int(lo)), int(hi)
    except (KeyError, TypeError, ValueError, OverflowError):
        return None


def _depth_hist(valid_m: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, int, int]:
    """Counts of valid depth (float64 metres; each value ``weights`` times) in the log-spaced bins, and the counts
    below and above them."""
    # bin i = [edge_i, edge_i+1), compared in float64 so boundary values land where the edges say
    idx = np.searchsorted(hist_edges(), valid_m, side="right") - 1
    w = np.ones(len(idx), np.int64) if weights is None else np.asarray(weights, np.int64)
    inside = (idx >= 0) & (idx < HIST_BINS)
    return (np.bincount(idx[inside], weights=w[inside], minlength=HIST_BINS).astype(np.int64),
            int(w[idx < 0].sum()), int(w[idx >= HIST_BINS].sum()))


def depth_partial(depths: Iterable[np.ndarray], preset: str) -> Partial:
    """The partial of a sequence of float32 depth frames (metres, 0 = invalid), each transformed pixel by pixel."""
    b = PartialBuilder(preset)
    for d in depths:
        b.add_metres(d)
    return b.finish()


def shard_partial(shard: str, preset: str, skip: frozenset[str] = frozenset()) -> Partial:
    """The partial of a shard's samples, less those whose keys are in ``skip`` (a selection's dropped ones)."""
    from .reader import ReadErrors, iter_shard

    errors = ReadErrors()
    b = PartialBuilder(preset)
    for s in iter_shard(shard, errors=errors, with_seg=False, stored=True):
        if s["key"] not in skip:
            b.add_stored(s["stored"], s["meta"])
    p = b.finish()
    p.errors = dict(errors.counts)
    return p


def _shard_task(preset: str, task: tuple[str, frozenset[str]]) -> dict[str, Any]:
    """One shard's partial, less the keys a selection drops; runs in this process, a worker or a Ray task (the
    driver caches it)."""
    shard, skip = task
    return shard_partial(shard, preset, skip).to_json()


#: a worker process must have at least this many frames of work to pay for its start and its last, unshared shard
MIN_FRAMES_PER_PROCESS = 200


def processes_for(workers: int, frames: int, tasks: int) -> int:
    """How many processes (this one included) to use: no more than asked, than cores, than tasks, and one per
    :data:`MIN_FRAMES_PER_PROCESS` frames of work, so a small job runs here alone."""
    return max(1, min(workers, usable_cpus(), tasks, frames // MIN_FRAMES_PER_PROCESS))


# ------------------------------------------------------------------------------------------------- the whole job

@dataclass
class _Shard:
    source: int
    path: str
    cache: Path
    key: dict[str, Any]
    samples: int
    skip: frozenset[str] = frozenset()  # keys a selection drops


def _cache_dir_for(set_dir: Path | str, preset: str, out: Path) -> Path:
    alt = out.parent / ".stats-cache" / hashlib.sha256(str(set_dir).encode()).hexdigest()[:16] / preset
    if storage.is_remote(set_dir):  # partials of a remote set are cached beside the output
        _mkdir_or_warn(alt)
        return alt
    d = set_dir / ".stats" / preset
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / f".write-test-{os.getpid()}"
        probe.write_text("")
        probe.unlink()
        return d
    except OSError:
        _mkdir_or_warn(alt)
        log.warning("%s is not writable; caching stats partials in %s", set_dir, alt)
        return alt


def _mkdir_or_warn(d: Path) -> None:
    """A cache folder; where none can be made (a full or read-only disk) the partials are computed uncached."""
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("cannot create the stats cache %s (%s); partials will not be cached", d, e.strerror or e)


class _PartialCache:
    """The per-shard partials on disk (each keyed by its shard's sha256 and the transform), as a pass's result
    store: a partial is saved by the driver as its task reports it."""

    def __init__(self, shards: list[_Shard]):
        self.shards = shards
        self._held: dict[int, dict[str, Any]] = {}

    def load(self, i: int) -> dict[str, Any] | None:
        if i not in self._held:
            s = self.shards[i]
            try:
                rec = load_json(s.cache, what="stats partial")
            except ParseError:
                return None
            if not isinstance(rec, dict) or rec.get("key") != s.key:
                return None
            try:
                Partial.from_json(rec["partial"])
            except (KeyError, TypeError, ValueError):
                return None
            self._held[i] = rec["partial"]
        return self._held[i]

    def done(self) -> set[int]:
        return {i for i in range(len(self.shards)) if self.load(i) is not None}

    def save(self, i: int, partial: dict[str, Any]) -> None:
        self._held[i] = partial
        s = self.shards[i]
        try:
            atomic_write_json(s.cache, {"key": s.key, "partial": partial})
        except OSError as e:
            log.warning("cannot cache stats partial %s (%s)", s.cache, e)


class StatsError(DefmError, ValueError):
    """Stats that cannot be computed as asked (no samples at all, an unknown mode)."""


def _dropped_by_shard(set_dir: Path | str, m: dict[str, Any], selection: str) -> dict[str, frozenset[str]]:
    """The keys a selection drops from a set, by shard path."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from ..format.manifest import INDEX_NAME, read_index
    from ..format.selection import open_selection

    t = read_index(storage.join(set_dir, m.get("index", INDEX_NAME)), ["key", "shard"],
                   max_rows=int(m["num_samples"]))
    kept = open_selection(selection).kept_mask(m, t.column("key"), storage.display(str(set_dir)))
    gone = t.filter(pa.array(~kept))
    out: dict[str, set[str]] = {}
    for k, sh in zip(gone.column("key").to_pylist(), pc.cast(gone.column("shard"), pa.string()).to_pylist()):
        out.setdefault(sh, set()).add(k)
    return {sh: frozenset(ks) for sh, ks in out.items()}


def compute_stats(mixture_or_set: Any, out: str | os.PathLike, *, preset: str = "paper", mode: str = "pixels",
                  workers: int = 1, resume: bool = True, plot: bool | str | os.PathLike = True,
                  progress: bool = True, base_dir: Any = None, selection: str | os.PathLike | None = None,
                  part: str | None = None, executor: str = "local", ray_address: str | None = None) -> dict[str, Any]:
    """Compute and write stats.json (and a PNG plot); returns the stats dict. See the module docstring.

    ``mixture_or_set``: a set directory or manifest.json, a mixture YAML, dict or MixtureConfig.
    ``plot``: True writes ``<out without .json>.png``; a path writes there; False skips it.
    ``selection``: only the samples a ``defm-data curate`` selection keeps, in every source (a source's own
    ``selection:`` in the mixture is honoured without it).
    ``part="i/N"``: compute only slice ``i`` of the shards' partials; the part that finds every partial in place
    (or a run without ``part``) writes stats.json. Before that it returns ``{"complete": False, ...}``.
    ``executor="ray"``: the shards' partials as Ray tasks (at ``ray_address``, ``RAY_ADDRESS`` or a local Ray).
    """
    from ..stream.mixture import MixtureError, compute_quotas, load_mixture

    if mode not in MODES:
        raise StatsError(f"stats: mode must be one of {MODES}, got {mode!r}")
    out = Path(out)
    mixture = load_mixture(mixture_or_set, base_dir=base_dir).with_selection(selection)
    fp = transform_fingerprint(preset)
    shards: list[_Shard] = []
    sizes: list[int] = []
    for si, src in enumerate(mixture.sources):
        n = 0
        for set_dir in src.paths:
            m = load_manifest(set_dir)
            cdir = _cache_dir_for(set_dir if storage.is_remote(set_dir) else Path(set_dir), preset, out)
            dropped = _dropped_by_shard(set_dir, m, src.selection) if src.selection is not None else {}
            for sh in m["shards"]:
                key = {"version": STATS_VERSION, "sha256": sh["sha256"], "preset": preset, "transform": fp,
                       "hist": [HIST_BINS, *HIST_RANGE], "vf_bins": VF_BINS}
                skip = dropped.get(sh["path"], frozenset())
                stem = sh["path"].rsplit("/", 1)[-1].removesuffix(".tar")
                if skip:  # a partial of fewer samples is another partial
                    key["skip"] = hashlib.sha256("\n".join(sorted(skip)).encode()).hexdigest()[:32]
                    stem += f".{key['skip'][:12]}"
                shards.append(_Shard(si, str(storage.join(set_dir, sh["path"])), cdir / f"{stem}.json", key,
                                     int(sh["num_samples"]) - len(skip), skip))
                n += int(sh["num_samples"]) - len(skip)
        sizes.append(n)
    if not sum(sizes):  # mean and std of nothing are NaN: an error, not a result
        paths = ", ".join(str(p) for src in mixture.sources for p in src.paths)
        raise StatsError(f"{mixture.origin}: no samples in {paths}; nothing to compute")
    try:
        quotas = compute_quotas(mixture, sizes)
    except MixtureError as e:
        if mode == "weighted":
            raise
        log.warning("mixture quotas unavailable (%s); weighted stats skipped", e)
        quotas = None
    if mode == "weighted" and not sum(quotas or ()):
        raise StatsError(f"{mixture.origin}: every source's quota is 0 (epoch_samples 0, or every weight 0), so "
                         "there is no epoch to weight by; use --mode pixels or give the sources a quota")

    cache = _PartialCache(shards)
    # this slice's tasks without a reusable partial: how many processes they are worth
    mine = PassOptions(part=part).task_range(len(shards))
    todo = [i for i in mine if not resume or cache.load(i) is None]
    if executor == "local":
        workers = processes_for(workers, sum(shards[i].samples for i in todo), len(todo))
    opts = PassOptions(workers=workers, part=part, executor=executor, ray_address=ray_address, progress=progress)
    # the transform runs on arrays of a few thousand values and the counts gain nothing from OpenCV's threads:
    # threads only cost here, even in one process
    with compute_threads(1):
        done = run_pass(_shard_task, preset, [(s.path, s.skip) for s in shards], cache, opts=opts,
                        weights=[s.samples for s in shards], desc=f"stats {preset}", unit="frame",
                        reusable=lambda i, r: resume, what="stats", lock=False, longest_first=True)
    if not done.complete:
        return {"complete": False, "part": part, "shards": {"total": len(shards), "done": done.finished,
                                                             "computed": done.run}}
    partials = [Partial.from_json(cache.load(i)) for i in range(len(shards))]  # type: ignore[arg-type]

    per_source = [Partial.empty() for _ in mixture.sources]
    for s, p in zip(shards, partials):
        assert p is not None
        per_source[s.source] = per_source[s.source].merge(p)
    total = Partial.empty()
    for p in per_source:
        total = total.merge(p)
    result = _assemble(mixture, per_source, total, quotas, preset, mode, len(shards), done.run)
    png = None if not plot else Path(plot) if not isinstance(plot, bool) else out.with_suffix(".png")
    for target, write in ((out, lambda: atomic_write_json(out, result)), (png, lambda: plot_stats(result, png))):
        if target is None:
            continue
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            write()
        except OSError as e:  # a full disk, a read-only folder: the partials computed so far stay cached
            raise StatsError(f"{target}: cannot write ({e.strerror or e}); a rerun after freeing space reuses "
                             "the per-shard partials cached so far") from e
    if png is not None:
        result["plot"] = str(png)
    return result


def _vf_summary(p: Partial) -> dict[str, Any]:
    edges = np.linspace(0.0, 1.0, VF_BINS + 1)
    return {"edges": edges.tolist(), "counts": p.vf_hist.tolist(),
            "mean": p.vf_sum / p.samples if p.samples else None}


def _hist_summary(p: Partial) -> dict[str, Any]:
    return {"edges_m": hist_edges().tolist(), "counts": p.depth_hist.tolist(), "below": p.below, "above": p.above,
            "invalid": p.invalid}


def _assemble(mixture, per_source: list[Partial], total: Partial, quotas: list[int] | None, preset: str, mode: str,
              num_shards: int, computed: int) -> dict[str, Any]:
    e = sum(quotas) if quotas else 0
    weights = [q / e for q in quotas] if quotas and e else None
    pix_mean, pix_std = total.moments.mean, total.moments.std
    modes: dict[str, Any] = {"pixels": {"mean": pix_mean.tolist(), "std": pix_std.tolist()}}
    if weights is not None:
        wm, ws = mixture_moments([(w, p.moments) for w, p in zip(weights, per_source)])
        modes["weighted"] = {"mean": wm.tolist(), "std": ws.tolist(), "weights": dict(zip(
            [s.name for s in mixture.sources], weights))}
    chosen = modes[mode]
    errors: dict[str, int] = {}
    for p in per_source:
        for k, v in p.errors.items():
            errors[k] = errors.get(k, 0) + v
    return {
        "format": "defm-stats", "version": STATS_VERSION, "preset": preset, "mode": mode,
        "mean": chosen["mean"], "std": chosen["std"], "modes": modes,
        "pixels_included": "all pixels of log1p3(depth, preset, normalize=False), holes included as the model sees them",
        "num_pixels": int(total.moments.n), "num_samples": total.samples,
        "per_source": {s.name: {"mean": p.moments.mean.tolist(), "std": p.moments.std.tolist(),
                                "num_pixels": int(p.moments.n), "num_samples": p.samples,
                                "weight": weights[i] if weights else None, "errors": p.errors}
                       for i, (s, p) in enumerate(zip(mixture.sources, per_source))},
        "histograms": {s.name: _hist_summary(p) for s, p in zip(mixture.sources, per_source)},
        "valid_fraction": {s.name: _vf_summary(p) for s, p in zip(mixture.sources, per_source)},
        "errors": errors, "shards": {"total": num_shards, "computed": computed, "reused": num_shards - computed},
        "source": mixture.origin,
    }


def plot_stats(stats: Mapping[str, Any], png: str | os.PathLike) -> Path:
    """Per-source depth histograms (log x) and valid-fraction distributions, as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.2))
    for name, h in stats["histograms"].items():
        edges = np.asarray(h["edges_m"])
        counts = np.asarray(h["counts"], dtype=np.float64)
        tot = counts.sum() + h["below"] + h["above"]
        if tot:
            a.stairs(counts / tot, edges, label=name)
    a.set_xscale("log")
    a.set_xlabel("depth [m] (valid pixels)")
    a.set_ylabel("fraction of valid pixels")
    a.set_title(f"depth histograms ({len(next(iter(stats['histograms'].values()))['counts'])} log bins)")
    for name, v in stats["valid_fraction"].items():
        counts = np.asarray(v["counts"], dtype=np.float64)
        if counts.sum():
            b.stairs(counts / counts.sum(), np.asarray(v["edges"]), label=f"{name} (mean {v['mean']:.2f})")
    b.set_xlabel("valid fraction per sample")
    b.set_ylabel("fraction of samples")
    b.set_title("valid-fraction distribution")
    for ax in (a, b):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    m = ", ".join(f"{x:.4f}" for x in stats["mean"])
    s = ", ".join(f"{x:.4f}" for x in stats["std"])
    fig.suptitle(f"{stats['preset']} / {stats['mode']}: mean [{m}]  std [{s}]  ({stats['num_samples']} samples)",
                 fontsize=10)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(png, f".{png.name}.tmp") as tmp:
            fig.savefig(tmp, dpi=100, format="png")
    finally:
        plt.close(fig)
    return png
