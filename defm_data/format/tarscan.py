"""Parsing shard tars strictly: every header's checksum, every size against the file and the limits.

Two readers share one member walker:

* :func:`scan_tar` reads a whole shard in order (``iter_samples``, ``verify``, ``shard``, ``stats``) and yields
  each sample's members with its byte range, which is what ``index.parquet`` records;
* :func:`parse_sample` reads one sample's byte range (the stream's random access by index offset).

Unlike :mod:`tarfile`, which ends an archive quietly at the first bad header, a bad header, a member cut short,
a missing end-of-archive marker or data after it raise :class:`TarFormatError` with the byte offset, so a reader
can count the problem and recover the rest of the shard from the index. GNU long names (``L``), pax ``path``
and ``size`` records and ustar name prefixes are honoured; members of other types are skipped unread.
"""
from __future__ import annotations

import os
import tarfile
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO, Iterator

from .limits import max_member_bytes
from .record import SampleError

BLOCK = 512
_REGULAR = (tarfile.REGTYPE, tarfile.AREGTYPE, tarfile.CONTTYPE)
_USTAR = b"ustar\x00"  # POSIX magic (GNU tars write "ustar  \0", which has no name prefix field)


class TarFormatError(SampleError):
    """A shard whose tar structure is broken at byte ``offset``; ``reason`` is ``corrupt_tar`` or
    ``truncated_shard``. ``pending`` is the sample being read when it broke (its members may be incomplete)."""

    def __init__(self, reason: str, message: str, offset: int, pending: "TarSample | None" = None):
        super().__init__(message, reason=reason)
        self.offset = offset
        self.pending = pending


@dataclass
class TarSample:
    """One sample's members as found in a shard, with the byte range they occupy (headers included)."""

    key: str
    offset: int
    size: int = 0
    members: dict[str, bytes] = field(default_factory=dict)
    problem: str | None = None  # a member refused for its size (the sample is corrupt; the tar is not)


@dataclass
class _Member:
    pos: int  # first block of the member (its long-name / pax headers included)
    end: int  # after its padded data
    key: str | None = None  # None: not a sample member (a directory, a link, a name without a dot)
    ext: str = ""
    data: bytes | None = None
    problem: str | None = None


def _pax_records(data: bytes, where: str, pos: int) -> dict[bytes, bytes]:
    """The records of a pax extended header (``"<len> <key>=<value>\\n"`` each)."""
    out: dict[bytes, bytes] = {}
    i = 0
    while i < len(data):
        sp = data.find(b" ", i)
        if sp < 0:
            break
        try:
            n = int(data[i:sp])
        except ValueError:
            raise TarFormatError("corrupt_tar", f"{where}: malformed pax header at byte {pos}", pos) from None
        if n <= sp - i or i + n > len(data):
            raise TarFormatError("corrupt_tar", f"{where}: malformed pax header at byte {pos}", pos)
        k, _, v = data[sp + 1:i + n - 1].partition(b"=")
        out[k] = v
        i += n
    return out


def _unsigned_checksum(hdr: bytes) -> int:
    """tarfile's unsigned checksum of a 512-byte header (the bytes summed, the checksum field as 8 spaces), in C: adler32's
    low half is 1 + the sum of its bytes modulo 65521, which is the sum itself for at most 256 bytes
    (256 · 255 < 65521), so the header goes in three pieces."""
    a = zlib.adler32
    return (a(hdr[:148]) & 0xFFFF) + (a(hdr[156:412]) & 0xFFFF) + (a(hdr[412:512]) & 0xFFFF) - 3 + 256


def parse_header(hdr: bytes, where: str, pos: int) -> tuple[str, int, bytes]:
    """``(name, size, type)`` of one 512-byte header; a fast path for plain octal headers, else ``frombuf``.

    The fast path checks the (unsigned) header checksum exactly as :mod:`tarfile` does; anything unusual
    (base-256 sizes, a signed checksum, bad fields) goes through ``TarInfo.frombuf``, which raises on a bad one.
    """
    try:
        chk = int(hdr[148:156].split(b"\0", 1)[0].strip() or b"-1", 8)
        size_field = hdr[124:136]
        if chk == _unsigned_checksum(hdr) and not size_field[0] & 0x80:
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
        raise TarFormatError("corrupt_tar", f"{where}: bad tar header at byte {pos} ({e})", pos) from e
    return ti.name, ti.size, ti.type


class _Source:
    """Random reads from an open shard (``BinaryIO``) or from one sample's bytes (a view: reads copy nothing)."""

    def __init__(self, data: memoryview | None = None, f: BinaryIO | None = None):
        self._data, self._f = data, f

    def read(self, pos: int, n: int) -> bytes | memoryview:
        if self._data is not None:
            return self._data[pos:pos + n]
        assert self._f is not None
        if self._f.tell() != pos:
            self._f.seek(pos)
        return self._f.read(n)

    def read_bytes(self, pos: int, n: int) -> bytes:
        data = self.read(pos, n)
        return data if isinstance(data, bytes) else bytes(data)


def _walk(src: _Source, pos: int, end: int, keep: frozenset[str], where: str, past_end: str) -> Iterator[_Member]:
    """Members from ``pos``; a zero block yields ``_Member(pos, pos)`` (end of archive) and stops.

    ``past_end`` is the reason given when a header or member runs past ``end``.
    """
    first: int | None = None  # where the current member's long-name / pax headers began
    long_name: str | None = None
    pax_size: int | None = None
    while pos < end:
        if pos + BLOCK > end:
            raise TarFormatError(past_end, f"{where}: tar header at byte {pos} cut short", pos)
        hdr = src.read_bytes(pos, BLOCK)
        if len(hdr) < BLOCK:
            raise TarFormatError(past_end, f"{where}: tar header at byte {pos} cut short", pos)
        if not any(hdr):
            yield _Member(pos, pos)
            return
        name, size, typ = parse_header(hdr, where, pos)
        if pax_size is not None:
            size, pax_size = pax_size, None
        start = pos + BLOCK
        if size < 0 or start + size > end:
            raise TarFormatError(past_end, f"{where}: member {name!r} at byte {pos} runs past byte {end}", pos)
        nxt = start + -(-size // BLOCK) * BLOCK
        first = pos if first is None else first
        if typ == tarfile.GNUTYPE_LONGNAME or typ in (tarfile.XHDTYPE, tarfile.SOLARIS_XHDTYPE):
            if size > 1 << 20:
                raise TarFormatError("corrupt_tar", f"{where}: {size}-byte name header at byte {pos}", pos)
            data = src.read_bytes(start, size)
            if typ == tarfile.GNUTYPE_LONGNAME:
                long_name = data.rstrip(b"\0").decode("utf-8", "surrogateescape")
            else:
                rec = _pax_records(data, where, pos)
                if b"path" in rec:
                    long_name = rec[b"path"].decode("utf-8", "surrogateescape")
                if b"size" in rec:
                    try:
                        pax_size = int(rec[b"size"])
                    except ValueError:
                        raise TarFormatError("corrupt_tar", f"{where}: bad pax size at byte {pos}", pos) from None
            pos = nxt
            continue
        m = _Member(first, nxt)
        name, long_name, first = long_name or name, None, None
        pos = nxt
        base = name.rsplit("/", 1)[-1]
        if typ not in _REGULAR or base.startswith("__") or "." not in base:
            yield m
            continue
        m.key, m.ext = base.split(".", 1)
        if m.ext in keep:
            if size > max_member_bytes(m.ext):
                m.problem = f"member {name!r} is {size} bytes, over the {max_member_bytes(m.ext)}-byte limit"
            else:
                m.data = src.read(start, size)
                if len(m.data) != size:
                    raise TarFormatError(past_end, f"{where}: member {name!r} at byte {m.pos} cut short", m.pos)
        yield m
    if first is not None:
        raise TarFormatError(past_end, f"{where}: the headers at byte {first} name no member", first)


def _first_nonzero(src: _Source, pos: int, end: int, chunk: int = 1 << 16) -> int | None:
    while pos < end:
        block = src.read(pos, min(chunk, end - pos))
        if not block:
            return None
        if any(block):
            return pos + next(i for i, b in enumerate(block) if b)
        pos += len(block)
    return None


def scan_tar(f: BinaryIO, keep: frozenset[str], where: str, *, start: int = 0,
             file_size: int | None = None) -> Iterator[TarSample]:
    """Every sample of an open shard from byte ``start``, in order, with its byte range.

    Raises :class:`TarFormatError` at the first structural problem (after yielding every complete sample
    before it): a bad header, a member cut short, no end-of-archive marker, or data after it.
    """
    size = os.fstat(f.fileno()).st_size if file_size is None else file_size
    src = _Source(f=f)
    cur: TarSample | None = None
    try:
        for m in _walk(src, start, size, keep, where, "truncated_shard"):
            if m.end == m.pos:  # end-of-archive marker: the rest of the file must be zeros
                if cur is not None:
                    yield cur
                    cur = None
                nz = _first_nonzero(src, m.pos, size)
                if nz is not None:
                    raise TarFormatError("corrupt_tar", f"{where}: data at byte {nz} after the end-of-archive "
                                                        f"marker at byte {m.pos}", m.pos)
                return
            if m.key is None:
                continue
            if cur is None or m.key != cur.key:
                if cur is not None:
                    yield cur
                cur = TarSample(m.key, m.pos)
            if m.data is not None:
                cur.members[m.ext] = m.data
            if m.problem is not None:
                cur.problem = m.problem
            cur.size = m.end - cur.offset
    except TarFormatError as e:
        e.pending = cur
        raise
    raise TarFormatError("truncated_shard", f"{where}: ends at byte {size} without an end-of-archive marker",
                         size, cur)


_ZERO_BLOCK = bytes(BLOCK)


def _plain_sample(blob: memoryview, keep: frozenset[str], where: str) -> tuple[str, dict] | None:
    """The members of a sample range that holds nothing but plain regular members of one key (what this tool
    writes), checked as :func:`_walk` checks them (every header's checksum, every size against the range and the
    limits); None for anything else — a long name, a pax header, a prefix, another type, a bad size — which the
    general walk then reads or refuses with its own message. The stream reads every sample through here."""
    n = len(blob)
    pos = 0
    key: str | None = None
    members: dict[str, bytes | memoryview] = {}
    while pos < n:
        if pos + BLOCK > n:
            return None
        hdr = bytes(blob[pos:pos + BLOCK])
        if hdr == _ZERO_BLOCK:
            break
        if hdr[156] not in _PLAIN_TYPES or (hdr[257:263] == _USTAR and hdr[345] != 0):
            return None
        name, size, _ = parse_header(hdr, where, pos)
        start = pos + BLOCK
        if size < 0 or start + size > n or "/" in name or name.startswith("__") or "." not in name:
            return None
        k, ext = name.split(".", 1)
        if key is None:
            key = k
        elif k != key:
            return None
        if ext in keep:
            if size > max_member_bytes(ext):
                return None
            members[ext] = bytes(blob[start:start + size]) if ext == "json" else blob[start:start + size]
        pos = start + -(-size // BLOCK) * BLOCK
    return None if key is None else (key, members)


_PLAIN_TYPES = (tarfile.REGTYPE[0], tarfile.AREGTYPE[0])


def parse_sample(blob: bytes, keep: frozenset[str], where: str) -> tuple[str, dict[str, bytes | memoryview]]:
    """``(key, {ext: data})`` from one sample's byte range; raises TarFormatError on any inconsistency.

    The arrays' members are views into ``blob`` (no copy of a frame's bytes); the JSON record is bytes."""
    plain = _plain_sample(memoryview(blob), keep, where)
    if plain is not None:
        return plain
    key: str | None = None
    members: dict[str, bytes | memoryview] = {}
    for m in _walk(_Source(data=memoryview(blob)), 0, len(blob), keep, where, "corrupt_tar"):
        if m.end == m.pos:
            break  # end-of-archive padding (never inside a sample's range in our shards, but harmless)
        if m.key is None:
            continue
        if key is None:
            key = m.key
        elif m.key != key:
            raise TarFormatError("corrupt_tar", f"{where}: members of two keys ({key!r}, {m.key!r}) in one sample "
                                                f"range", m.pos)
        if m.problem is not None:
            raise SampleError(f"{where}: {m.problem}")
        if m.data is not None:
            members[m.ext] = bytes(m.data) if m.ext == "json" else m.data  # json.loads takes no view
    if key is None:
        raise TarFormatError("corrupt_tar", f"{where}: no member in the sample's byte range", 0)
    return key, members
