"""Writing and reading webdataset tar shards.

Writing: members are added in a fixed order with fixed metadata (mtime 0, uid/gid 0, mode 0444, no user
names, USTAR/GNU headers from :mod:`tarfile`), so the same samples give byte-identical shards. A shard is written
under ``.<name>.tmp`` and renamed only once closed, so a crash never leaves a shard that looks complete.

Reading is :mod:`defm_data.format.tarscan` (strict parsing, never extraction).
"""
from __future__ import annotations

import hashlib
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from .. import storage

MEMBER_ORDER = ("json", "depth.zst", "seg.zst")
DEFAULT_MAX_COUNT = 1000
DEFAULT_MAX_BYTES = 256 * 1024 * 1024


@dataclass
class ShardInfo:
    path: str  # relative to the set directory
    num_samples: int
    bytes: int
    sha256: str
    first_key: str = ""
    last_key: str = ""

    def to_json(self) -> dict:
        return {"path": self.path, "num_samples": self.num_samples, "bytes": self.bytes, "sha256": self.sha256,
                "first_key": self.first_key, "last_key": self.last_key}


@dataclass
class _Entry:
    key: str
    offset: int
    size: int


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.size = size
    ti.mtime = 0
    ti.mode = 0o444
    ti.uid = ti.gid = 0
    ti.uname = ti.gname = ""
    return ti


def sha256_file(path: str | os.PathLike, bufsize: int = 1 << 20) -> str:
    if storage.is_remote(path):
        return storage.sha256(path)
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


class HashingReader:
    """A file read by a parser that seeks (the strict tar scan), hashed front to back as it goes: the sha256 of
    the whole file from the one read the parse makes.

    Bytes the parser skips (members it does not keep, a jump to the next index row after damage) are read and
    hashed as it passes them; a backward seek re-reads without hashing again. :meth:`hexdigest` hashes what is left
    up to ``size``. So ``verify`` and ``shard`` read a shard (a remote object too) once, not once to hash and
    again to decode. ``copy_to`` (an open file) receives every byte as it is hashed: a local copy from that one
    read.
    """

    def __init__(self, f: BinaryIO, size: int, bufsize: int = 1 << 20, copy_to: BinaryIO | None = None):
        self._f, self.size, self._bufsize, self._copy = f, size, bufsize, copy_to
        self._hash = hashlib.sha256()
        self._hashed = 0  # the bytes [0, _hashed) are in the hash
        self._pos = 0
        self._at = f.tell()  # where the file is: asking it each time (tell) costs more than the read

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = os.SEEK_SET) -> int:
        if whence != os.SEEK_SET:
            raise ValueError("HashingReader seeks only from the start")
        self._pos = pos
        return pos

    def _read_at(self, pos: int, n: int) -> bytes:
        if self._at != pos:
            self._f.seek(pos)
        data = self._f.read(n)
        self._at = pos + len(data)
        return data

    def _hash_up_to(self, pos: int) -> None:
        """Read and hash the bytes [_hashed, pos) that the parser skipped."""
        while self._hashed < pos:
            chunk = self._read_at(self._hashed, min(self._bufsize, pos - self._hashed))
            if not chunk:
                break
            self._take(chunk)

    def read(self, n: int = -1) -> bytes:
        if self._pos > self._hashed:
            self._hash_up_to(self._pos)
        data = self._read_at(self._pos, n)
        end = self._pos + len(data)
        if end > self._hashed:
            self._take(memoryview(data)[self._hashed - self._pos:])
        self._pos = end
        return data

    def _take(self, b: bytes | memoryview) -> None:
        self._hash.update(b)
        if self._copy is not None:
            self._copy.write(b)
        self._hashed += len(b)

    def hexdigest(self) -> str:
        """The sha256 of the file's first ``size`` bytes (the rest is read now if the parse stopped early)."""
        self._hash_up_to(self.size)
        return self._hash.hexdigest()

    def close(self) -> None:
        self._f.close()


def member_bytes(key: str, members: dict[str, bytes]) -> bytes:
    """One sample's tar members in the fixed order: each header, its data and the padding to a 512-byte block.

    Tar members are position-independent (a header holds no offset), so these are the sample's bytes at any place
    of any shard; the shard writer and the fragments of a parallel conversion both produce them here.
    """
    parts = []
    for ext in sorted(members, key=lambda e: (MEMBER_ORDER.index(e) if e in MEMBER_ORDER else 99, e)):
        data = members[ext]
        parts.append(member_header(f"{key}.{ext}", len(data)))
        parts.append(data)
        parts.append(tarfile.NUL * (-len(data) % tarfile.BLOCKSIZE))
    return b"".join(parts)


def _gnu_header(name: str, size: int) -> bytes:
    return _tarinfo(name, size).tobuf(tarfile.GNU_FORMAT, tarfile.ENCODING, "surrogateescape")


_TEMPLATE = _gnu_header("", 0)
#: the header checksum of the template without its name and size fields (tarfile: 8 spaces for the checksum field)
_TEMPLATE_SUM = 256 + sum(_TEMPLATE[:124]) + sum(_TEMPLATE[136:148]) + sum(_TEMPLATE[156:])
_MAX_OCTAL_SIZE = 8 ** 11


def member_header(name: str, size: int) -> bytes:
    """Exactly the header ``TarFile.addfile`` writes for a member of ours in GNU format (fixed metadata), built
    from a template: :mod:`tarfile`'s ``tobuf`` costs ~50 µs a header, a third of a small sample's whole write.
    Names over 100 bytes (a GNU long-name header first) and sizes beyond 11 octal digits take ``tobuf`` itself."""
    raw = name.encode(tarfile.ENCODING, "surrogateescape")
    if len(raw) > 100 or not 0 <= size < _MAX_OCTAL_SIZE:
        return _gnu_header(name, size)
    size_field = b"%011o\x00" % size
    checksum = _TEMPLATE_SUM + sum(raw) + sum(size_field)
    return b"".join((raw, bytes(100 - len(raw)), _TEMPLATE[100:124], size_field, _TEMPLATE[136:148],
                     b"%06o\x00 " % checksum, _TEMPLATE[156:]))


def end_of_archive(size: int) -> bytes:
    """What TarFile.close appends to a tar of ``size`` bytes: two zero blocks, then zeros to a whole record."""
    size += 2 * tarfile.BLOCKSIZE
    return tarfile.NUL * (2 * tarfile.BLOCKSIZE + (-size % tarfile.RECORDSIZE))


class TarShard:
    """One shard being written: ``add(key, members)`` (or ``add_raw`` with :func:`member_bytes`) then ``close()``
    (atomic rename). The sha256 is computed as the bytes are written, so it costs no second read."""

    def __init__(self, directory: Path, name: str):
        self.final = directory / name
        self.tmp = directory / f".{name}.tmp"
        self.name = name
        self._f = open(self.tmp, "wb")
        self._hash = hashlib.sha256()
        self.entries: list[_Entry] = []
        self.bytes = 0

    def add(self, key: str, members: dict[str, bytes]) -> _Entry:
        return self.add_raw(key, member_bytes(key, members))

    def add_raw(self, key: str, blob: bytes | memoryview) -> _Entry:
        """Append one sample's :func:`member_bytes`."""
        self._write(blob)
        entry = _Entry(key, self.bytes - len(blob), len(blob))
        self.entries.append(entry)
        return entry

    def _write(self, b: bytes | memoryview) -> None:
        self._hash.update(b)
        self._f.write(b)
        self.bytes += len(b)

    def close(self) -> ShardInfo:
        self._write(end_of_archive(self.bytes))
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        os.replace(self.tmp, self.final)
        return ShardInfo(self.name, len(self.entries), self.final.stat().st_size, self._hash.hexdigest(),
                         self.entries[0].key if self.entries else "", self.entries[-1].key if self.entries else "")

    def abort(self) -> None:
        """Discard the shard. Closing may fail the way writing did (a full disk): the file is closed and removed
        regardless, so no descriptor outlives the shard."""
        try:
            self._f.close()
        except OSError:
            pass
        self.tmp.unlink(missing_ok=True)


def sample_size_estimate(members: dict[str, bytes]) -> int:
    """The bytes a sample adds to a shard, as the shard cut counts them (data plus one header block per member,
    plus one block of slack)."""
    return sum(len(v) for v in members.values()) + 512 * (len(members) + 1)


@dataclass
class ShardSink:
    """Cuts a stream of samples into shards bounded by sample count and bytes.

    ``prefix`` names the shards ``<prefix>-<j:04d>.tar``. Returns per-shard info and per-sample index rows.
    """

    directory: Path
    prefix: str
    max_count: int = DEFAULT_MAX_COUNT
    max_bytes: int = DEFAULT_MAX_BYTES
    shards: list[ShardInfo] = field(default_factory=list)
    rows: list[dict] = field(default_factory=list)
    _cur: TarShard | None = None

    def add(self, key: str, members: dict[str, bytes], row: dict) -> None:
        self._cut(sample_size_estimate(members))
        self._record(key, self._cur.add(key, members), row)

    def add_raw(self, key: str, blob: bytes | memoryview, size_estimate: int, row: dict) -> None:
        """Like :meth:`add` for a sample already turned into :func:`member_bytes`; ``size_estimate`` is its
        :func:`sample_size_estimate`, so the shards are cut exactly where :meth:`add` would cut them."""
        self._cut(size_estimate)
        self._record(key, self._cur.add_raw(key, blob), row)

    def _cut(self, size: int) -> None:
        if self._cur is not None and (len(self._cur.entries) >= self.max_count or
                                      (self._cur.entries and self._cur.bytes + size > self.max_bytes)):
            self._close_current()
        if self._cur is None:
            self._cur = TarShard(self.directory, f"{self.prefix}-{len(self.shards):04d}.tar")

    def _record(self, key: str, entry: _Entry, row: dict) -> None:
        assert self._cur is not None
        self.rows.append({**row, "key": key, "shard": self._cur.name, "offset": entry.offset, "size": entry.size})

    def _close_current(self) -> None:
        assert self._cur is not None
        self.shards.append(self._cur.close())
        self._cur = None

    def close(self) -> tuple[list[ShardInfo], list[dict]]:
        if self._cur is not None:
            self._close_current()
        return self.shards, self.rows

    def abort(self) -> None:
        if self._cur is not None:
            self._cur.abort()
            self._cur = None
