"""Random access to one sample of a tar shard: ``pread`` its byte range, then parse it.

The index gives each sample's offset and size in its shard: the span of its tar headers and member data. The
range is parsed by :func:`defm_data.format.tarscan.parse_sample` (every header checksum checked; GNU long names
and pax records honoured). Only the member extensions the caller keeps are returned; everything else (e.g. a
``.pyd``/``.pth``/``.pkl`` member) is skipped without being looked at, so nothing is ever unpickled.
"""
from __future__ import annotations

import os
import stat
from collections import OrderedDict
from typing import Any, Iterable

from .. import storage

from ..format.limits import max_sample_bytes
from ..format.record import SampleError
from ..format.tarscan import parse_sample

__all__ = ["SampleReadError", "ShardFiles", "parse_sample"]


class SampleReadError(SampleError):
    """A sample whose bytes cannot be read; ``reason`` is a short counter name."""

    def __init__(self, reason: str, message: str):
        super().__init__(message, reason=reason)


class ShardFiles:
    """An LRU of open shard file descriptors (per process; re-created after fork/unpickle). Shards at URLs are
    read through :class:`defm_data.storage.reader.RemoteReader` (``remote``: its read mode and cache)."""

    def __init__(self, max_open: int = 64, remote: Any = None):
        self.max_open = max_open
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._pid = os.getpid()
        if remote is not None:  # checked now, not at the first remote read (where it would read as a bad shard)
            from ..storage.reader import ReadOptions

            remote = ReadOptions.coerce(remote)
        self._remote_options = remote
        self._remote: Any = None
        self._buf = bytearray()
        self._expected: dict[str, tuple[str, int]] = {}

    def expect(self, shards: dict[str, tuple[str, int]]) -> None:
        """``{url: (sha256, bytes)}`` of remote shards from their manifests: a cached copy must be that content."""
        self._expected.update(shards)
        if self._remote is not None:
            self._remote.expect(shards)

    def _remote_reader(self) -> Any:
        if self._remote is None:
            from ..storage.reader import RemoteReader

            self._remote = RemoteReader(self._remote_options, self._expected)
        return self._remote

    def prefetch(self, refs: Iterable[tuple[str, int, int]], *, restart: bool = False) -> None:
        """The next ``(path, offset, size)`` reads in order, so remote ones are fetched ahead (local: nothing)."""
        remote = [r for r in refs if storage.is_remote(r[0])]
        if remote or restart and self._remote is not None:
            self._remote_reader().prefetch(remote, restart=restart)

    def _read_remote(self, path: str, offset: int, size: int) -> bytes:
        try:
            data = self._remote_reader().read(path, offset, size)
        except storage.ObjectNotFound as e:
            raise SampleReadError("missing_shard", str(e)) from e
        except OSError as e:  # StorageError after the retries, or a cache failure
            raise SampleReadError("unreadable_shard", storage.redact(str(e))) from e
        if len(data) != size:
            raise SampleReadError("truncated_shard", f"{path}: sample at byte {offset} needs {size} bytes, "
                                                     f"the object holds {len(data)} there (truncated shard)")
        return data

    def _fd(self, path: str) -> int:
        if self._pid != os.getpid():  # forked: descriptors are shared with the parent's file offsets; reopen
            self._fds.clear()
            self._pid = os.getpid()
        fd = self._fds.get(path)
        if fd is not None:
            self._fds.move_to_end(path)
            return fd
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)  # O_NONBLOCK: opening a FIFO must not wait
        except FileNotFoundError as e:
            raise SampleReadError("missing_shard", f"{path}: shard file missing ({e})") from e
        except OSError as e:
            raise SampleReadError("unreadable_shard", f"{path}: cannot open ({e})") from e
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise SampleReadError("unreadable_shard", f"{path}: not a regular file")
        self._fds[path] = fd
        if len(self._fds) > self.max_open:
            _, old = self._fds.popitem(last=False)
            os.close(old)
        return fd

    def read(self, path: str, offset: int, size: int) -> bytes:
        """``size`` bytes at ``offset``; the range is checked against the limits before anything is allocated."""
        data = self.read_view(path, offset, size)
        return data if isinstance(data, bytes) else bytes(data)

    def read_view(self, path: str, offset: int, size: int) -> bytes | memoryview:
        """Like :meth:`read`, but a local read lands in this reader's own buffer and is valid only until its next
        read: the stream's way, as a new buffer for every sample would fault its pages in one by one (50 page
        faults a 640×480 sample with glibc's default malloc, a fifth of the stream's time)."""
        if offset < 0 or not 0 < size <= max_sample_bytes():
            raise SampleReadError("index_mismatch", f"{path}: impossible sample range {size} bytes at {offset}")
        if path not in self._fds and storage.is_remote(path):  # an open descriptor: a local shard
            return self._read_remote(path, offset, size)
        fd = self._fd(path)
        if len(self._buf) < size:
            self._buf = bytearray(max(size, 2 * len(self._buf)))
        view = memoryview(self._buf)[:size]
        try:
            got = os.preadv(fd, [view], offset)
        except OSError as e:
            raise SampleReadError("unreadable_shard", f"{path}: read at {offset} failed ({e})") from e
        if got != size:
            raise SampleReadError("truncated_shard", f"{path}: sample at byte {offset} needs {size} bytes, "
                                                     f"file holds {got} (truncated shard)")
        return view

    def close(self) -> None:
        if self._pid == os.getpid():
            for fd in self._fds.values():
                os.close(fd)
        self._fds.clear()

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open, "remote": self._remote_options, "expected": self._expected}

    def __setstate__(self, st: dict) -> None:
        self.__init__(st["max_open"], st.get("remote"))  # type: ignore[misc]
        self.expect(st.get("expected") or {})

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass
