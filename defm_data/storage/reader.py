"""Reading sample byte ranges of remote shards, in two modes, with a prefetcher driven by the stream's plan.

* ``ranged`` (default): one ranged GET per sample, exactly its byte range from the index, so the bytes fetched
  equal the bytes needed and no local disk is used. The stream knows each worker's next samples in advance (its
  plan is a pure function of the position), hands them to :meth:`RemoteReader.prefetch`, and up to
  ``concurrency`` GETs (at most ``window_bytes`` in flight) run ahead of the consumer, so throughput is not bound
  by the per-request latency (a process reaches about ``concurrency / latency`` samples/s).
* ``cached``: whole shards are downloaded into a node-local :class:`~defm_data.storage.cache.ShardCache` (byte
  limit, LRU, one download per shard per node) and samples are read from there; the next shards of the plan are
  fetched in the background. It pairs with ``shuffle_buffer`` (windows of shards) to bound the working set.
  The consumer tells the reader each shard's sha256 and size from the set's manifest (:meth:`RemoteReader.expect`):
  the cache keeps copies by content, and a shard whose bytes are not the manifest's is refused, so a set replaced
  under the same URLs is never read from an older copy.

:class:`ReadOptions` comes from the stream's ``remote=`` argument or the environment: ``DEFM_REMOTE_MODE``,
``DEFM_SHARD_CACHE``, ``DEFM_SHARD_CACHE_BYTES``, ``DEFM_REMOTE_CONCURRENCY``.
"""
from __future__ import annotations

import os
import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Mapping

from . import fs
from .cache import ShardCache, parse_bytes
from .errors import ObjectChanged, StorageError

MODES = ("ranged", "cached")
Ref = tuple[str, int, int]  # (url, offset, size)


@dataclass(frozen=True)
class ReadOptions:
    mode: str = "ranged"
    concurrency: int = 16  # GETs in flight per process: ~16/latency samples/s each; more threads fight for the GIL
    window_bytes: int = 32 << 20
    cache_dir: str | None = None
    cache_bytes: int | None = None
    cache_ahead: int = 2  # shards fetched ahead of the consumer in cached mode

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise StorageError(f"remote read mode must be one of {MODES}, got {self.mode!r}")
        if self.concurrency < 1 or self.window_bytes < 1:
            raise StorageError("remote reads need concurrency >= 1 and window_bytes >= 1")

    @classmethod
    def coerce(cls, value: "ReadOptions | Mapping[str, Any] | str | None") -> "ReadOptions":
        """From an instance, a mapping of fields, a mode name, or None (the environment's defaults)."""
        if isinstance(value, ReadOptions):
            return value
        env = os.environ
        base: dict[str, Any] = {}
        if env.get("DEFM_REMOTE_MODE"):
            base["mode"] = env["DEFM_REMOTE_MODE"]
        if env.get("DEFM_REMOTE_CONCURRENCY"):
            base["concurrency"] = int(env["DEFM_REMOTE_CONCURRENCY"])
        if isinstance(value, str):
            base["mode"] = value
        elif isinstance(value, Mapping):
            unknown = set(value) - set(cls.__dataclass_fields__)
            if unknown:
                raise StorageError(f"remote read options: unknown keys {sorted(unknown)} "
                                   f"(allowed: {sorted(cls.__dataclass_fields__)})")
            base.update(value)
        elif value is not None:
            raise StorageError(f"remote read options: expected a mapping or a mode name, got {type(value).__name__}")
        if base.get("cache_bytes") is not None:
            base["cache_bytes"] = parse_bytes(base["cache_bytes"])
        return cls(**base)


class RemoteReader:
    """Byte ranges of remote shards for one process; re-created (empty) in each DataLoader worker."""

    def __init__(self, options: ReadOptions | Mapping[str, Any] | str | None = None,
                 expected: Mapping[str, tuple[str, int]] | None = None):
        self.options = ReadOptions.coerce(options)
        self._expected: dict[str, tuple[str, int]] = dict(expected or {})
        self._pid = os.getpid()
        self._reset()

    def expect(self, shards: Mapping[str, tuple[str, int]]) -> None:
        """``{url: (sha256, bytes)}`` of shards as their set's manifest records them (what the cache must hold)."""
        self._expected.update(shards)

    def _reset(self) -> None:
        self._lock = threading.Lock()
        self._pool: ThreadPoolExecutor | None = None
        self._plan: deque[Ref] = deque()
        self._inflight: dict[Ref, deque[Future]] = {}
        self._inflight_bytes = 0
        self._inflight_n = 0
        self._cache: ShardCache | None = None
        self._cache_jobs: dict[str, Future] = {}
        self._changed: dict[str, StorageError] = {}  # shards refused as not the manifest's: never fetched again

    def _check_fork(self) -> None:
        if self._pid != os.getpid():  # a forked child must not touch the parent's threads
            self._pid = os.getpid()
            self._reset()

    def _executor(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.options.concurrency, thread_name_prefix="defm-fetch")
        return self._pool

    @property
    def cache(self) -> ShardCache:
        if self._cache is None:
            self._cache = ShardCache(self.options.cache_dir, self.options.cache_bytes)
        return self._cache

    # ------------------------------------------------------------------------------------------ planning
    def prefetch(self, refs: Iterable[Ref], *, restart: bool = False) -> None:
        """Append the consumer's next reads, in the order it will ask for them (``restart`` drops the old plan)."""
        self._check_fork()
        with self._lock:
            if restart:  # a new iteration: reads planned by an abandoned one are never asked for
                self._plan.clear()
                self._inflight.clear()
                self._inflight_n = self._inflight_bytes = 0
            self._plan.extend(refs)
        self._top_up()

    def _top_up(self) -> None:
        if self.options.mode == "cached":
            self._top_up_cached()
            return
        o = self.options
        with self._lock:
            while self._plan and self._inflight_n < o.concurrency and self._inflight_bytes < o.window_bytes:
                ref = self._plan.popleft()
                fut = self._executor().submit(fs.read_range, ref[0], ref[1], ref[2])
                self._inflight.setdefault(ref, deque()).append(fut)
                self._inflight_n += 1
                self._inflight_bytes += ref[2]

    def _top_up_cached(self) -> None:
        with self._lock:
            for k in [k for k, f in self._cache_jobs.items() if f.done()]:
                del self._cache_jobs[k]
            ahead: list[str] = []
            for url, _, _ in self._plan:
                if url not in ahead:
                    ahead.append(url)
                if len(ahead) >= self.options.cache_ahead:
                    break
            for url in ahead:
                if url not in self._cache_jobs and url not in self._changed:
                    self._cache_jobs[url] = self._executor().submit(self._ensure, url)

    def _ensure(self, url: str) -> str:
        """The local copy of the shard at ``url``: the version its manifest records, where that is known."""
        bad = self._changed.get(url)
        if bad is not None:
            raise bad
        sha, size = self._expected.get(url, (None, None))
        try:
            return str(self.cache.ensure(url, size, sha))
        except ObjectChanged as e:
            self._changed[url] = e
            raise

    # ------------------------------------------------------------------------------------------ reading
    def read(self, url: str, offset: int, size: int) -> bytes:
        """The bytes of ``url[offset:offset+size]`` (short when the object is shorter)."""
        self._check_fork()
        ref = (url, int(offset), int(size))
        if self.options.mode == "cached":
            return self._read_cached(ref)
        fut = None
        with self._lock:
            q = self._inflight.get(ref)
            if q:
                fut = q.popleft()
                if not q:
                    del self._inflight[ref]
                self._inflight_n -= 1
                self._inflight_bytes -= ref[2]
            elif self._plan and self._plan[0] == ref:  # asked for before its GET was started
                self._plan.popleft()
        try:
            return fut.result() if fut is not None else fs.read_range(*ref)
        finally:
            self._top_up()

    def _read_cached(self, ref: Ref) -> bytes:
        url, offset, size = ref
        with self._lock:
            while self._plan and self._plan[0] != ref and self._plan[0][0] == url:
                self._plan.popleft()  # skipped (substituted) reads of the same shard
            if self._plan and self._plan[0] == ref:
                self._plan.popleft()
            job = self._cache_jobs.get(url)
        self._top_up_cached()
        for _ in range(3):  # the shard may be evicted between ensure() and open() by another process
            path = job.result() if job is not None else self._ensure(url)
            job = None
            try:
                fd = os.open(path, os.O_RDONLY)  # opened per read: an evicted shard's blocks are never held
            except FileNotFoundError:
                continue
            try:
                return os.pread(fd, size, offset)
            finally:
                os.close(fd)
        raise StorageError(f"{path}: evicted from the shard cache three times while being read "
                           "(the cache is too small for the processes sharing it)")

    def close(self) -> None:
        if self._pool is not None and self._pid == os.getpid():
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._reset()

    def __getstate__(self) -> dict[str, Any]:
        return {"options": asdict(self.options), "expected": self._expected}

    def __setstate__(self, st: dict[str, Any]) -> None:
        self.__init__(st["options"], st.get("expected"))  # type: ignore[misc]
