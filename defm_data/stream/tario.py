"""Random access to one sample of a tar shard: ``pread`` its byte range, parse its member headers.

The index gives each sample's offset and size in its shard: the span of its tar headers and member data. Headers
are parsed with :meth:`tarfile.TarInfo.frombuf`, which checks each header's checksum; GNU long names (``L``) and
pax ``path`` records are honoured. Only the member extensions the caller keeps are returned; everything else
(e.g. a ``.pyd``/``.pth``/``.pkl`` member) is skipped without being looked at, so nothing is ever unpickled.
"""
from __future__ import annotations

import os
import tarfile
from collections import OrderedDict
from typing import Any, Iterable

from .. import storage

BLOCK = 512


class SampleReadError(Exception):
    """A sample whose bytes cannot be read or parsed; ``reason`` is a short counter name."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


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

    def _remote_reader(self) -> Any:
        if self._remote is None:
            from ..storage.reader import RemoteReader

            self._remote = RemoteReader(self._remote_options)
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
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError as e:
            raise SampleReadError("missing_shard", f"{path}: shard file missing ({e})") from e
        except OSError as e:
            raise SampleReadError("unreadable_shard", f"{path}: cannot open ({e})") from e
        self._fds[path] = fd
        if len(self._fds) > self.max_open:
            _, old = self._fds.popitem(last=False)
            os.close(old)
        return fd

    def read(self, path: str, offset: int, size: int) -> bytes:
        if storage.is_remote(path):
            return self._read_remote(path, offset, size)
        fd = self._fd(path)
        try:
            data = os.pread(fd, size, offset)
        except OSError as e:
            raise SampleReadError("unreadable_shard", f"{path}: read at {offset} failed ({e})") from e
        if len(data) != size:
            raise SampleReadError("truncated_shard", f"{path}: sample at byte {offset} needs {size} bytes, "
                                                     f"file holds {len(data)} (truncated shard)")
        return data

    def close(self) -> None:
        if self._pid == os.getpid():
            for fd in self._fds.values():
                os.close(fd)
        self._fds.clear()

    def __getstate__(self) -> dict:
        return {"max_open": self.max_open, "remote": self._remote_options}

    def __setstate__(self, st: dict) -> None:
        self.__init__(st["max_open"], st.get("remote"))  # type: ignore[misc]

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


def _pax_path(data: bytes) -> str | None:
    """The ``path`` record of a pax extended header, if any (records are ``"<len> <key>=<value>\\n"``)."""
    pos = 0
    while pos < len(data):
        sp = data.find(b" ", pos)
        if sp < 0:
            break
        try:
            n = int(data[pos:sp])
        except ValueError:
            raise SampleReadError("corrupt_tar", "malformed pax header") from None
        rec = data[sp + 1:pos + n - 1]
        if n <= 0:
            raise SampleReadError("corrupt_tar", "malformed pax header")
        k, _, v = rec.partition(b"=")
        if k == b"path":
            return v.decode("utf-8", "surrogateescape")
        pos += n
    return None


_USTAR = b"ustar\x00"  # POSIX magic (GNU tars write "ustar  \0", which has no name prefix field)


def _header(hdr: bytes, where: str, pos: int) -> tuple[str, int, bytes]:
    """(name, size, type) of one header; a fast path for plain octal headers, else ``TarInfo.frombuf``.

    The fast path checks the (unsigned) header checksum exactly as ``tarfile`` does; anything unusual (base-256
    sizes, a signed checksum, bad fields) goes through ``frombuf``, which raises on a truly bad header.
    """
    try:
        chk = int(hdr[148:156].split(b"\0", 1)[0].strip() or b"-1", 8)
        size_field = hdr[124:136]
        if chk == sum(hdr[:148]) + 256 + sum(hdr[156:]) and not size_field[0] & 0x80:
            size = int(size_field.split(b"\0", 1)[0].strip() or b"0", 8)
            name = hdr[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            if hdr[257:263] == _USTAR and hdr[345] != 0:
                name = hdr[345:500].split(b"\0", 1)[0].decode("utf-8", "surrogateescape") + "/" + name
            return name, size, hdr[156:157]
    except ValueError:
        pass
    try:
        ti = tarfile.TarInfo.frombuf(hdr, "utf-8", "surrogateescape")
    except tarfile.HeaderError as e:
        raise SampleReadError("corrupt_tar", f"{where}: bad tar header at +{pos} ({e})") from e
    return ti.name, ti.size, ti.type


def parse_sample(blob: bytes, keep: frozenset[str], where: str) -> tuple[str, dict[str, bytes]]:
    """``(key, {ext: bytes})`` from one sample's byte range; raises SampleReadError on any inconsistency."""
    pos, n = 0, len(blob)
    key: str | None = None
    members: dict[str, bytes] = {}
    long_name: str | None = None
    while pos + BLOCK <= n:
        hdr = blob[pos:pos + BLOCK]
        if hdr.count(0) == BLOCK:
            break  # end-of-archive padding (never inside a sample's range in our shards, but harmless)
        hname, size, typ = _header(hdr, where, pos)
        start = pos + BLOCK
        end = start + size
        if size < 0 or end > n:
            raise SampleReadError("corrupt_tar", f"{where}: member {hname!r} runs past the sample's byte range")
        pos = start + -(-size // BLOCK) * BLOCK
        if typ == tarfile.GNUTYPE_LONGNAME:
            long_name = blob[start:end].rstrip(b"\0").decode("utf-8", "surrogateescape")
            continue
        if typ in (tarfile.XHDTYPE, tarfile.SOLARIS_XHDTYPE):
            long_name = _pax_path(blob[start:end]) or long_name
            continue
        name = long_name or hname
        long_name = None
        if typ not in tarfile.REGULAR_TYPES:
            continue
        base = name.rsplit("/", 1)[-1]
        if base.startswith("__") or "." not in base:
            continue
        k, ext = base.split(".", 1)
        if key is None:
            key = k
        elif k != key:
            raise SampleReadError("corrupt_tar", f"{where}: members of two keys ({key!r}, {k!r}) in one sample range")
        if ext in keep:
            members[ext] = blob[start:end]
    if key is None:
        raise SampleReadError("corrupt_tar", f"{where}: no member in the sample's byte range")
    return key, members
