"""``MixtureStream``: a weighted, deterministic, exactly resumable torch ``IterableDataset`` over converted sets.

Semantics in one paragraph (details in docs/loader.md): an epoch is ``E`` global positions. The
:class:`~defm_data.stream.plan.Schedule` says which source fills each position; the source's draw number gives a
pass and a position in that pass's permutation, hence a sample id; the index gives its shard, offset and size,
and the sample is read with one ``pread``. Rank ``r`` of ``W`` reads positions ``start + r + W·i`` for
``i < ⌊(E − start)/W⌋`` (round-robin; the last ``(E − start) mod W`` positions are dropped, so every rank yields
the same count). DataLoader worker ``w`` of ``K`` takes the rank's local batches ``β ≡ w (mod K)`` of
``batch_size`` samples, so a DataLoader with that batch size delivers the rank's sequence in order. The state is
``{epoch, position}``: the global positions consumed form the prefix ``[0, position)``, hence resume is exact,
O(1), and valid for any new world size.

A sample that cannot be read or decoded is counted and replaced by a deterministic substitute from the same
source, so counts per rank never change (no DDP hang) and the replacement is the same on every rerun.
"""
from __future__ import annotations

import atexit
import logging
import math
import os
import threading
import warnings
import weakref
from typing import Any, Callable, Iterator, Mapping

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..format.codec import DEPTH_MEMBER, SEG_MEMBER
from ..format.record import SampleError, decode_members
from .. import storage
from ..malloc import keep_freed_memory
from ..storage.retry import STATS as RETRY_STATS
from .index import SourceIndex, key_digest
from .mixture import MixtureConfig, compute_quotas, fingerprint, load_mixture
from .plan import PassOrder, Schedule, derive, draws_to_samples
from .tario import ShardFiles, parse_sample

# A mixture of up to this many sources builds every source's index when it opens, so an index that disagrees with
# its manifest is an error there. A larger one builds each index when the stream first draws from it (under the
# node cache's lock, once per node): a cold open of 10 000 sources would otherwise build 10 000 indexes (about a
# minute) before its first sample, most of which the first minutes of training never touch.
EAGER_INDEX_SOURCES = 64

log = logging.getLogger("defm_data.stream")

STATE_KIND = "defm-mixture-stream"
STATE_VERSION = 1
KEEP = frozenset(("json", DEPTH_MEMBER, SEG_MEMBER))
#: counters visible in ``stream.errors`` and in ``state_dict()["errors"]``
ERROR_REASONS = ("missing_shard", "unreadable_shard", "truncated_shard", "corrupt_tar", "corrupt_sample",
                 "index_mismatch", "substituted")
#: transient storage errors (5xx, throttling, timeouts, resets) that a retry overcame; also in ``stream.errors``
RETRIED = "retried"
_MAX_ROWS = 128  # error-counter rows: row 0 = main process, row 1 + w = DataLoader worker w
_CHUNK = 512  # positions planned per vectorised step
_SUBSTITUTE_TRIES = 8
_LOG_EXAMPLES = 5
_Ref = tuple[int, int, int, int]  # an index row: (file, offset, size, key digest)


def _worker_local_indices(n_local: int, batch: int, worker: int, num_workers: int) -> Iterator[np.ndarray]:
    """The rank-local sample indices of one DataLoader worker, in order, ``_CHUNK`` at a time.

    Worker ``w`` of ``K`` takes whole batches ``β ≡ w (mod K)``. Computed chunk by chunk, so start-up time and
    memory do not grow with the epoch.
    """
    j = 0
    while True:
        jj = j + np.arange(_CHUNK, dtype=np.int64)  # this worker's j-th sample is element j % b of its batch j // b
        local = (worker + num_workers * (jj // batch)) * batch + jj % batch
        local = local[local < n_local]
        if not len(local):
            return
        yield local
        j += _CHUNK


class StreamError(RuntimeError):
    """The stream cannot continue (a source too broken to substitute from, a state that does not fit)."""


def dist_info() -> tuple[int, int]:
    """(rank, world size) from an initialised torch.distributed, else RANK/WORLD_SIZE (torchrun), else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    return 0, 1


class MixtureStream(IterableDataset):
    """Stream a mixture of converted sets; see the module docstring and docs/loader.md.

    Args:
        mixture: a mixture YAML path, dict, :class:`MixtureConfig`, or one set directory / manifest.json.
        seed: overrides the mixture's seed.
        rank, world_size: default from :func:`dist_info` at construction (construct after init_process_group).
        transform: applied to each decoded sample dict ``{"key","depth","meta","seg"?,"source"}``; may return
            anything. Runs in the DataLoader worker.
        transform_factory: ``factory(options) -> callable``, called once per source whose config has a
            ``transform`` mapping; that callable replaces ``transform`` for the source's samples.
        epoch: the starting epoch.
        shuffle: False streams every source in stored order (evaluation); quotas and interleaving stay.
        shuffle_buffer: None (default) = a full sample-level permutation per pass; an int ``B`` = shard order
            shuffled, then samples permuted within consecutive windows of ``B`` samples (read locality; an exact,
            stateless stand-in for a ``B``-sample shuffle buffer).
        batch_size: the worker split unit; must equal the DataLoader's batch size when ``num_workers > 1``
            (:meth:`loader` sets it). Irrelevant for ``num_workers <= 1``.
        with_seg: decode ``seg.zst`` members when present.
        max_errors: raise :class:`StreamError` once this many samples (per process) failed; None = no limit.
        index_cache: where the memory-mapped per-source index lives (None: $DEFM_STREAM_CACHE or
            ~/.cache/defm-data/stream-index; False: in memory only).
        base_dir: for a dict mixture, the folder its relative paths resolve against (default: cwd).
        remote: how sets at URLs are read: ``"ranged"`` (default: one ranged GET per sample, prefetched from the
            plan) or ``"cached"`` (whole shards in a node-local cache), or a mapping of
            :class:`defm_data.storage.reader.ReadOptions` fields (mode, concurrency, cache_dir, cache_bytes...).
        storage_options: fsspec options for every URL of the mixture (a source's own ``storage_options:`` win).
    """

    def __init__(self, mixture: Any, *, seed: int | None = None, rank: int | None = None,
                 world_size: int | None = None, transform: Callable[[dict], Any] | None = None,
                 transform_factory: Callable[[Mapping[str, Any]], Callable[[dict], Any]] | None = None,
                 epoch: int = 0, shuffle: bool = True, shuffle_buffer: int | None = None, batch_size: int = 1,
                 with_seg: bool = True, max_errors: int | None = None, index_cache: Any = None,
                 base_dir: Any = None, remote: Any = None, storage_options: Mapping[str, Any] | None = None) -> None:
        super().__init__()
        self.mixture: MixtureConfig = load_mixture(mixture, base_dir=base_dir,
                                                   storage_options=storage_options).with_seed(seed)
        self.seed = self.mixture.seed
        r, w = dist_info()
        self.rank = r if rank is None else int(rank)
        self.world_size = w if world_size is None else int(world_size)
        if not (self.world_size >= 1 and 0 <= self.rank < self.world_size):
            raise ValueError(f"MixtureStream: need 0 <= rank < world_size, got rank={self.rank} world={self.world_size}")
        if shuffle_buffer is not None and int(shuffle_buffer) < 1:
            raise ValueError("MixtureStream: shuffle_buffer must be None or >= 1")
        self.transform = transform
        self.shuffle = bool(shuffle)
        self.shuffle_buffer = None if shuffle_buffer is None else int(shuffle_buffer)
        self.batch_size = int(batch_size)
        self.with_seg = with_seg
        self.max_errors = max_errors
        self.names = [s.name for s in self.mixture.sources]
        self.indexes = [SourceIndex(s.paths, cache_root=index_cache, selection=s.selection)
                        for s in self.mixture.sources]
        self.sizes = [ix.n for ix in self.indexes]
        self.quotas = compute_quotas(self.mixture, self.sizes)
        self.epoch_samples = int(sum(self.quotas))
        self.fingerprint = fingerprint(self.mixture, self.sizes, self.quotas, {
            "shuffle": self.shuffle, "shuffle_buffer": self.shuffle_buffer,
            "content": [ix.digest for ix in self.indexes]})
        self._source_transforms: dict[int, Callable[[dict], Any]] = {}
        if transform_factory is not None:
            for i, s in enumerate(self.mixture.sources):
                if s.transform:
                    self._source_transforms[i] = transform_factory(s.transform)
        # The live state (_epoch, _pos) belongs to the main process. Workers read the *published* iteration start
        # from _ctl, shared memory (fork: inherited; spawn: torch passes the handle), so set_epoch /
        # load_state_dict reach persistent workers too. It is published before workers start an iteration and
        # never moved while they may still be starting (spawn workers can start seconds late).
        self._epoch, self._pos = int(epoch), 0
        self._ctl = torch.zeros(2, dtype=torch.int64).share_memory_()  # [epoch, start position]
        self._ctl_np: np.ndarray | None = None  # a numpy view of _ctl (cheap per-sample writes), per process
        self._publish()
        self._err = torch.zeros(_MAX_ROWS, len(ERROR_REASONS), dtype=torch.int64).share_memory_()
        self._err_base = dict.fromkeys(ERROR_REASONS, 0)
        self._retried = torch.zeros(_MAX_ROWS, dtype=torch.int64).share_memory_()
        self._remote = any(storage.is_remote(p) for s in self.mixture.sources for p in s.paths)
        self._files = ShardFiles(remote=remote)
        for ix in self.indexes:
            self._files.expect(ix.remote_shards)
        self._retries_seen = 0
        self._orders: list[PassOrder] | None = None
        self._logged = 0
        if len(self.indexes) <= EAGER_INDEX_SOURCES:  # build (and cache) them now, in the main process
            for ix in self.indexes:
                ix.prepare()

    # ------------------------------------------------------------------------------------------ state
    @property
    def epoch(self) -> int:
        return self._epoch

    @property
    def position(self) -> int:
        """Global positions of the current epoch already consumed (a prefix of the epoch)."""
        return self._pos

    def _ctl_view(self) -> np.ndarray:
        if self._ctl_np is None:
            self._ctl_np = self._ctl.numpy()
        return self._ctl_np

    def _publish(self) -> None:
        c = self._ctl_view()
        c[0], c[1] = self._epoch, self._pos

    def __len__(self) -> int:
        """Samples per rank in a full epoch."""
        return self.epoch_samples // self.world_size

    @property
    def remaining(self) -> int:
        """Samples this rank yields from the current position to the end of the epoch."""
        return max(0, self.epoch_samples - self.position) // self.world_size

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch; a different epoch starts at its beginning, the same one keeps a resumed position."""
        if int(epoch) != self._epoch:
            self._epoch, self._pos = int(epoch), 0
        self._publish()

    def _advance_epoch(self, from_epoch: int) -> None:
        if self._epoch == from_epoch:
            self._epoch, self._pos = from_epoch + 1, 0
        self._publish()

    @property
    def errors(self) -> dict[str, int]:
        """Samples skipped (and substituted) so far, by reason, summed over this process and its workers."""
        tot = self._err.sum(dim=0).tolist()
        out = {r: int(tot[i]) + self._err_base.get(r, 0) for i, r in enumerate(ERROR_REASONS)}
        out[RETRIED] = int(self._retried.sum()) + self._err_base.get(RETRIED, 0)
        return out

    def state_dict(self, consumed: int | None = None) -> dict[str, Any]:
        """The resume state. Identical on every rank in lockstep training, so saving rank 0's is enough.

        ``consumed``: with a plain DataLoader and ``num_workers > 0`` the stream cannot see what the loop took;
        pass the number of samples this rank consumed since the epoch (or the resume) began. Not needed when
        iterating in-process or through :meth:`loader`.
        """
        pos = self.position if consumed is None else self.position + self.world_size * int(consumed)
        return {"kind": STATE_KIND, "version": STATE_VERSION, "seed": self.seed, "epoch": self.epoch,
                "position": min(pos, self.epoch_samples), "epoch_samples": self.epoch_samples,
                "world_size": self.world_size, "fingerprint": self.fingerprint, "errors": self.errors}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue exactly where ``state`` left off. Another world size is fine: positions are global."""
        if state.get("kind") != STATE_KIND or int(state.get("version", 0)) > STATE_VERSION:
            raise StreamError(f"not a MixtureStream state (kind={state.get('kind')!r}, version={state.get('version')!r})")
        if state["fingerprint"] != self.fingerprint or int(state["seed"]) != self.seed:
            diff = [k for k in ("seed", "epoch_samples") if state.get(k) != getattr(self, k)]
            raise StreamError(
                "cannot resume: the saved state belongs to a different mixture (fingerprint "
                f"{state['fingerprint']} vs {self.fingerprint}; differing: {', '.join(diff) or 'sources, sizes, quotas, shard contents or shuffle settings'})")
        pos = int(state["position"])
        if not 0 <= pos <= self.epoch_samples:
            raise StreamError(f"cannot resume: position {pos} outside the epoch [0, {self.epoch_samples}]")
        if int(state["world_size"]) != self.world_size:
            log.info("resuming a world-size-%s state with world size %s: continuing from global position %s",
                     state["world_size"], self.world_size, pos)
        self._epoch, self._pos = int(state["epoch"]), pos
        self._publish()
        self._err.zero_()
        self._retried.zero_()
        self._err_base = {r: int(state.get("errors", {}).get(r, 0)) for r in (*ERROR_REASONS, RETRIED)}

    # ------------------------------------------------------------------------------------------ planning
    def _pass_orders(self) -> list[PassOrder]:
        if self._orders is None:
            self._orders = [PassOrder(self.seed, i, ix.shard_counts, shuffle=self.shuffle, block=self.shuffle_buffer)
                            for i, ix in enumerate(self.indexes)]
        return self._orders

    def plan(self, epoch: int, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(source, sample id)`` for global positions of ``epoch`` — the whole plan, as a pure function."""
        src, k = Schedule(self.quotas, self.seed, epoch).locate(positions)
        return src, draws_to_samples(self._pass_orders(), self.quotas, epoch, src, k)

    def local_positions(self, start: int | None = None) -> np.ndarray:
        """Global positions this rank reads from ``start`` (default: the current position) to the epoch's end."""
        start = self.position if start is None else start
        n = max(0, self.epoch_samples - start) // self.world_size
        return start + self.rank + self.world_size * np.arange(n, dtype=np.int64)

    # ------------------------------------------------------------------------------------------ iteration
    def __iter__(self) -> Iterator[Any]:
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        if info is None:
            epoch, start = self._epoch, self._pos
        else:  # a DataLoader worker: the start the main process published
            epoch, start = (int(v) for v in self._ctl_view())
        n_local = max(0, self.epoch_samples - start) // self.world_size
        b = max(1, self.batch_size)
        if nw > 1 and b == 1 and wid == 0:
            warnings.warn("MixtureStream with num_workers > 1 and batch_size=1: the DataLoader interleaves workers "
                          "per batch, so pass batch_size= (or use stream.loader(...)) for in-order delivery and "
                          "exact resume", stacklevel=2)
        schedule = Schedule(self.quotas, self.seed, epoch)
        orders = self._pass_orders()
        row = 0 if info is None else 1 + wid % (_MAX_ROWS - 1)
        ctl = self._ctl_view()
        self._retries_seen = RETRY_STATS.retries
        for chunk, li in enumerate(_worker_local_indices(n_local, b, wid, nw)):
            pos = start + self.rank + self.world_size * li
            src, k = schedule.locate(pos)
            ids = draws_to_samples(orders, self.quotas, epoch, src, k)
            refs: list[_Ref | None] = [None] * len(li)
            for s in np.unique(src):  # shard/offset/size of the whole chunk, one vectorised lookup per source
                sel = np.flatnonzero(src == s)
                f, off, size, kh = self.indexes[int(s)].locate(ids[sel])
                for j, fi, oi, zi, hi in zip(sel.tolist(), f.tolist(), off.tolist(), size.tolist(), kh.tolist()):
                    refs[j] = (fi, oi, zi, hi)
            if self._remote:  # the plan says what comes next: remote reads start before they are asked for
                self._files.prefetch([(self.indexes[int(src[j])].shard_paths[r[0]], r[1], r[2])
                                      for j, r in enumerate(refs) if r is not None and r[0] >= 0],
                                     restart=chunk == 0)
            for j in range(len(li)):
                s = int(src[j])
                sample = self._read(s, int(ids[j]), int(pos[j]), epoch, row, refs[j])
                if info is None:  # in-process: the consumer has this sample once it is yielded
                    self._pos = start + self.world_size * (int(li[j]) + 1)
                    ctl[1] = self._pos
                tr = self._source_transforms.get(s, self.transform)
                yield tr(sample) if tr is not None else sample
        if info is None:
            self._advance_epoch(epoch)

    def __getstate__(self) -> dict[str, Any]:
        st = dict(self.__dict__)
        st["_orders"] = None
        st["_ctl_np"] = None  # the receiver makes its own view of the shared tensor
        return st

    def _count_retries(self, row: int) -> None:
        n = RETRY_STATS.retries
        if n != self._retries_seen:
            self._retried[row] += max(0, n - self._retries_seen)
            self._retries_seen = n

    def _count(self, row: int, reason: str, message: str) -> None:
        self._err[row, ERROR_REASONS.index(reason)] += 1
        if self._logged < _LOG_EXAMPLES:
            self._logged += 1
            log.warning("skipped sample (%s): %s", reason, message)
        if self.max_errors is not None and int(self._err[row, :-1].sum()) > self.max_errors:
            raise StreamError(f"more than max_errors={self.max_errors} unreadable samples; last: {message}")

    def _read(self, s: int, sid: int, pos: int, epoch: int, row: int, ref: _Ref | None = None) -> dict[str, Any]:
        """Read and decode sample ``sid`` of source ``s``; on failure, deterministic substitutes from ``s``."""
        ix = self.indexes[s]
        last = ""
        for attempt in range(_SUBSTITUTE_TRIES + 1):
            if attempt or ref is None:
                if attempt:
                    sid = derive(self.seed, "substitute", s, epoch, pos, attempt) % ix.n
                f, o, z, h = ix.locate(np.asarray([sid]))
                ref = (int(f[0]), int(o[0]), int(z[0]), int(h[0]))
            try:
                out = self._fetch(ix, ref)
            except SampleError as e:
                self._count(row, e.reason, str(e))
                last = str(e)
                continue
            finally:
                if self._remote:
                    self._count_retries(row)
            if attempt:
                self._err[row, ERROR_REASONS.index("substituted")] += 1
            out["source"] = self.names[s]
            return out
        raise StreamError(f"source {self.names[s]!r}: {_SUBSTITUTE_TRIES + 1} samples in a row unreadable at global "
                          f"position {pos} of epoch {epoch} (last: {last}); run `defm-data verify` on its sets")

    def _fetch(self, ix: SourceIndex, ref: _Ref) -> dict[str, Any]:
        """One sample from its index row: read the byte range, check it holds the row's key, decode it."""
        fi, offset, size, keyhash = ref
        if fi < 0:
            raise SampleError(f"{ix.set_dirs[0]}: an index row names no listed shard or an impossible range",
                              reason="index_mismatch")
        path = ix.shard_paths[fi]
        where = f"{path}@{offset}"
        key, members = parse_sample(self._files.read_view(path, offset, size), KEEP, where)
        if key_digest(key) != keyhash:
            raise SampleError(f"{where}: holds sample {key!r}, not the one its index row names",
                              reason="index_mismatch")
        try:
            return decode_members(key, members, with_seg=self.with_seg)
        except SampleError as e:
            raise SampleError(f"{where}: {e}") from None

    # ------------------------------------------------------------------------------------------ loader
    def loader(self, batch_size: int, **kwargs: Any) -> "StreamLoader":
        """A :class:`StreamLoader` (a torch DataLoader) that keeps this stream's state in step with the loop."""
        return StreamLoader(self, batch_size=batch_size, **kwargs)

    def summary_lines(self) -> list[str]:
        """Human-readable plan summary (for the CLI): quotas, passes per epoch, split."""
        out = [f"mixture {self.mixture.origin}: seed {self.seed}, {self.epoch_samples} samples/epoch, "
               f"rank {self.rank}/{self.world_size} reads {len(self)} (dropped {self.epoch_samples % self.world_size})"]
        for name, n, q in zip(self.names, self.sizes, self.quotas):
            share = q / self.epoch_samples if self.epoch_samples else 0.0
            out.append(f"  {name:24s} {n:>10d} samples  quota {q:>10d} ({share:6.1%})  {q / n if n else 0:.3f} passes/epoch")
        return out

    def __repr__(self) -> str:
        srcs = ", ".join(f"{n}={q}" for n, q in zip(self.names, self.quotas))
        return (f"MixtureStream(epoch={self.epoch}, position={self.position}, epoch_samples={self.epoch_samples}, "
                f"rank={self.rank}/{self.world_size}, quotas: {srcs})")


class StreamLoader(DataLoader):
    """A plain torch DataLoader over a :class:`MixtureStream` that counts the batches the loop consumed.

    It sets the stream's worker-split unit to ``batch_size`` so batches arrive in the rank's sequence order, and
    after each batch moves the stream's position, so ``stream.state_dict()`` (or ``loader.state_dict()``) at any
    step resumes exactly after the last batch the loop received, whatever ``num_workers`` and prefetching do.
    """

    def __init__(self, stream: MixtureStream, *, batch_size: int, **kwargs: Any) -> None:
        if not isinstance(stream, MixtureStream):
            raise TypeError("StreamLoader needs a MixtureStream")
        if kwargs.get("sampler") is not None or kwargs.get("batch_sampler") is not None or kwargs.get("shuffle"):
            raise ValueError("StreamLoader: the stream orders itself; do not pass sampler, batch_sampler or shuffle")
        stream.batch_size = int(batch_size)
        kwargs["worker_init_fn"] = _WorkerStart(kwargs.get("worker_init_fn"))
        super().__init__(stream, batch_size=batch_size, **kwargs)
        self.stream = stream

    def __iter__(self) -> Iterator[Any]:  # type: ignore[override]
        s = self.stream
        s._publish()  # before any worker (re)starts its iterator
        epoch, start = s.epoch, s.position
        n_local = s.remaining
        taken = 0
        inner = super().__iter__()
        _shut_down_at_exit(inner)
        for batch in inner:
            taken = min(taken + s.batch_size, n_local)
            if s.epoch == epoch:  # (in-process iteration advances the epoch itself at its very end)
                s._pos = start + s.world_size * taken  # live state only: workers may still be reading _ctl
            yield batch
        s._advance_epoch(epoch)

    def state_dict(self) -> dict[str, Any]:
        return self.stream.state_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.stream.load_state_dict(state)

    def __len__(self) -> int:
        n = self.stream.remaining
        b = self.stream.batch_size
        return n // b if self.drop_last else math.ceil(n / b)


#: the iterators of loaders with worker processes that may still be running
_LIVE: "weakref.WeakSet[Any]" = weakref.WeakSet()
_LIVE_LOCK = threading.Lock()
_EXIT_HOOK: list[bool] = []


def _shut_down_at_exit(it: Any) -> None:
    """Stop ``it``'s workers when the interpreter exits with the iterator still alive (a ``sys.exit`` or an
    exception in the middle of an epoch). torch skips that shutdown once exit has begun, and the queues of
    spawned workers then leave "leaked semaphore" warnings; this hook runs before torch's own (atexit is last
    in, first out) and shuts them down the normal way."""
    if not hasattr(it, "_shutdown_workers"):
        return  # no worker processes
    with _LIVE_LOCK:
        _LIVE.add(it)
        if not _EXIT_HOOK:
            atexit.register(_shut_down_live)
            _EXIT_HOOK.append(True)


def _shut_down_live() -> None:
    for it in list(_LIVE):
        try:
            it._shutdown_workers()
        except Exception:  # noqa: BLE001 - exiting anyway: a worker that will not stop is left to the OS
            pass


class _WorkerStart:
    """A loader worker's ``worker_init_fn``: keep freed memory (:mod:`defm_data.malloc`: a worker allocates the
    same large buffers sample after sample), then the caller's own ``worker_init_fn``, if any. Picklable, for
    workers that are spawned rather than forked."""

    def __init__(self, then: Callable[[int], None] | None) -> None:
        self.then = then

    def __call__(self, worker_id: int) -> None:
        keep_freed_memory()
        if self.then is not None:
            self.then(worker_id)
