"""Writing and reading webdataset tar shards.

Writing: members are added in a fixed order with fixed metadata (mtime 0, uid/gid 0, mode 0444, no user
names, USTAR/GNU headers from :mod:`tarfile`), so the same samples give byte-identical shards. A shard is written
under ``.<name>.tmp`` and renamed only once closed, so a crash never leaves a shard that looks complete.

Reading is :mod:`defm_data.format.tarscan` (strict parsing, never extraction).
"""
from __future__ import annotations

import hashlib
import io
import os
import tarfile
from dataclasses import dataclass, field
from pathlib import Path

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


class TarShard:
    """One shard being written: ``add(key, members)`` then ``close()`` (atomic rename)."""

    def __init__(self, directory: Path, name: str):
        self.final = directory / name
        self.tmp = directory / f".{name}.tmp"
        self.name = name
        self._f = open(self.tmp, "wb")
        self._hash = hashlib.sha256()
        self._tar = tarfile.open(fileobj=_HashingWriter(self._f, self._hash), mode="w", format=tarfile.GNU_FORMAT)
        self.entries: list[_Entry] = []
        self.bytes = 0

    def add(self, key: str, members: dict[str, bytes]) -> _Entry:
        start = self._tar.offset
        for ext in sorted(members, key=lambda e: (MEMBER_ORDER.index(e) if e in MEMBER_ORDER else 99, e)):
            data = members[ext]
            self._tar.addfile(_tarinfo(f"{key}.{ext}", len(data)), io.BytesIO(data))
        entry = _Entry(key, start, self._tar.offset - start)
        self.entries.append(entry)
        self.bytes = self._tar.offset
        return entry

    def close(self) -> ShardInfo:
        self._tar.close()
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
            for close in (self._tar.close, self._f.close):
                try:
                    close()
                except OSError:
                    pass
        finally:
            self.tmp.unlink(missing_ok=True)


class _HashingWriter(io.RawIOBase):
    """Hashes what tarfile writes, so a shard's sha256 costs no second read."""

    def __init__(self, f, h):
        self._f, self._h, self._pos = f, h, 0

    def writable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def write(self, b) -> int:
        self._h.update(b)
        n = self._f.write(b)
        self._pos += n
        return n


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
        size = sum(len(v) for v in members.values()) + 512 * (len(members) + 1)
        if self._cur is not None and (len(self._cur.entries) >= self.max_count or
                                      (self._cur.entries and self._cur.bytes + size > self.max_bytes)):
            self._close_current()
        if self._cur is None:
            self._cur = TarShard(self.directory, f"{self.prefix}-{len(self.shards):04d}.tar")
        entry = self._cur.add(key, members)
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
