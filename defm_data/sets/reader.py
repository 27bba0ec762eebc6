"""Reading converted sets: ``iter_samples(path)`` yields ``{"key", "depth", "meta"}`` (+ ``"seg"``).

Shards are read in order by :func:`defm_data.format.tarscan.scan_tar`, and every sample goes through
:func:`defm_data.format.record.decode_members` (the record validator, bounded decoding). Nothing a shard holds
escapes as an exception: a sample that fails is skipped and counted in :class:`ReadErrors` by reason, and a
broken tar (a bad header, a member cut short, a missing end-of-archive marker) is counted and the rest of the
shard is recovered from ``index.parquet``: reading resumes at the first index row after the damage.

What happens to a sample that cannot be read is the caller's choice, through ``errors=``:

* ``None`` (the default): skipped, and **logged**: one warning per shard that lost samples (logger
  ``defm_data.sets.reader``), with the count by reason and the first example. A library call never loses data
  silently, and one flipped bit in a 60 M-sample set does not stop an evaluation or a preview.
* a :class:`ReadErrors`: skipped and counted there, without a warning (the caller reports them: ``stats``,
  ``embed``, ``shard``).
* ``"raise"``: the first problem raises :class:`SampleReadError`, naming the shard and the reason.
"""
from __future__ import annotations

import contextlib
import os
import stat
from collections import Counter
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Literal, Union

import pyarrow as pa
import pyarrow.compute as pc

from ..format.codec import DEPTH_MEMBER, SEG_MEMBER
from ..format.manifest import (INDEX_NAME, MANIFEST_NAME, ManifestError, load_manifest, read_index,
                               resolve_set_dir)
from ..format.record import SampleError, decode_members
from ..format.shards import HashingReader
from ..format.tarscan import TarFormatError, TarSample, scan_tar
from ..errors import DefmError
from .. import storage

log = logging.getLogger("defm_data.sets.reader")

#: the only member extensions a reader ever looks at; anything else in a shard is ignored unread
KNOWN_MEMBERS = ("json", DEPTH_MEMBER, SEG_MEMBER)
_KEEP = frozenset(KNOWN_MEMBERS)
_UNITS_DIR = "units"  # conversion parts keep their index rows in units/unit-*.parquet


@dataclass
class ReadErrors:
    """Counts of what a reader skipped, by reason, with a few examples (visible to a training loop)."""

    counts: Counter = field(default_factory=Counter)
    examples: dict[str, list[str]] = field(default_factory=dict)

    def add(self, reason: str, example: str) -> None:
        self.counts[reason] += 1
        ex = self.examples.setdefault(reason, [])
        if len(ex) < 5:
            ex.append(example)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_json(self) -> dict[str, Any]:
        return {"counts": dict(self.counts), "examples": self.examples}

    def summary(self) -> str:
        """``"2 samples (corrupt_tar: 1, corrupt_sample: 1); first: <example>"``."""
        reasons = ", ".join(f"{r}: {n}" for r, n in self.counts.most_common())
        first = next((ex[0] for ex in self.examples.values() if ex), "")
        return f"{self.total} sample{'s' if self.total != 1 else ''} ({reasons}); first: {first}"


class SampleReadError(DefmError):
    """A sample or shard that could not be read, raised for ``errors="raise"`` (the message names the shard)."""


class _RaiseOnError(ReadErrors):
    def add(self, reason: str, example: str) -> None:
        raise SampleReadError(f"{reason}: {example}")


#: what a reader does with a sample that fails (see the module docstring)
OnError = Union[ReadErrors, Literal["raise"], None]


@dataclass(frozen=True)
class IndexRow:
    key: str
    offset: int
    size: int


@dataclass
class ShardSample:
    """A sample group as found in a shard, and its decoded sample (None when it failed and was counted)."""

    tar: TarSample
    sample: dict[str, Any] | None


def _rows_from(table: pa.Table, shard: str) -> list[IndexRow]:
    t = table.filter(pc.equal(table.column("shard").cast(pa.string()), shard))
    rows = []
    for k, o, z in zip(t.column("key").to_pylist(), t.column("offset").to_pylist(), t.column("size").to_pylist()):
        if isinstance(k, str) and isinstance(o, int) and isinstance(z, int):
            rows.append(IndexRow(k, o, z))
    return sorted(rows, key=lambda r: r.offset)


def index_rows_for(shard_path: str | os.PathLike) -> list[IndexRow] | None:
    """The index rows of one shard, sorted by offset, from its set's ``index.parquet`` (or a local conversion
    part's ``units/*.parquet``); None when there is no readable index beside it."""
    d, name = storage.parent(shard_path), storage.basename(shard_path)
    cols = ["key", "shard", "offset", "size"]
    try:
        if storage.exists(storage.join(d, MANIFEST_NAME)):
            m = load_manifest(d)
            index = read_index(storage.join(d, m.get("index", INDEX_NAME)), cols, max_rows=m["num_samples"])
            return _rows_from(index, name)
        if storage.is_remote(d):
            return None
        units = sorted((Path(d) / _UNITS_DIR).glob("unit-*.parquet"))
        if units:
            return [r for u in units for r in _rows_from(read_index(u, cols), name)] or None
    except (OSError, ValueError, KeyError, TypeError, pa.ArrowException, ManifestError, storage.StorageError):
        return None
    return None


def _decode(ts: TarSample, where: str, errors: ReadErrors, with_seg: bool,
            stored: bool = False) -> dict[str, Any] | None:
    if ts.problem is not None:
        errors.add("corrupt_sample", f"{where}: {ts.key}: {ts.problem}")
        return None
    try:
        return decode_members(ts.key, ts.members, with_seg=with_seg, stored=stored)
    except SampleError as e:
        errors.add(e.reason, f"{where}@{ts.offset}: {e}")
        return None


@dataclass
class ShardRead:
    """What one read of a shard saw besides its samples: its size, and the sha256 of all of its bytes (both None
    when it could not be opened; the digest also None when a read failed)."""

    size: int | None = None
    sha256: str | None = None
    copy_to: BinaryIO | None = None  # given: receives every byte of the shard, in order, from the same read


def scan_shard(path: str | os.PathLike, *, errors: ReadErrors | None = None, with_seg: bool = True,
               rows: list[IndexRow] | None = None, decode: bool = True,
               stored: bool = False, read: ShardRead | None = None) -> Iterator[ShardSample]:
    """Every sample group of one shard with its byte range, decoded; problems are counted in ``errors``.

    After a broken tar structure the scan resumes at the first index row (``rows``, else the set's index)
    beyond the damage; the sample being read when it broke is kept only if the index says it was complete (with
    no index, if it decodes).
    ``decode=False`` only walks the tar (``sample`` is then always None); ``stored=True`` decodes the stored
    array as ``"stored"`` instead of metres (see :func:`defm_data.format.record.decode_members`). With ``read``,
    the same pass hashes the whole file (:class:`~defm_data.format.shards.HashingReader`) and fills in its size
    and sha256 once the scan has run to its end.
    """
    errors = errors if errors is not None else ReadErrors()
    where = storage.display(path)
    try:
        f, size = _open_shard(path)
    except (FileNotFoundError, storage.ObjectNotFound):
        errors.add("missing_shard", f"{where}: shard file missing")
        return
    except _NotAFile:
        errors.add("unreadable_shard", f"{where}: not a regular file")
        return
    except (OSError, storage.StorageError) as e:
        errors.add("unreadable_shard", f"{where}: cannot open ({e})")
        return
    hashing = None
    if read is not None:
        read.size = size
        f = hashing = HashingReader(f, size, copy_to=read.copy_to)  # type: ignore[assignment]
    with contextlib.closing(f):
        start = 0
        while True:
            try:
                try:
                    for ts in scan_tar(f, _KEEP, where, start=start, file_size=size):
                        yield ShardSample(ts, _decode(ts, where, errors, with_seg, stored) if decode else None)
                    done = True
                except TarFormatError as e:
                    done = False
                    if rows is None:
                        rows = index_rows_for(path) or []
                    pending = e.pending  # complete if the index says so; with no index, decoding decides
                    if pending is not None and (not rows or IndexRow(pending.key, pending.offset, pending.size) in rows):
                        yield ShardSample(pending, _decode(pending, where, errors, with_seg, stored) if decode else None)
                    nxt = next((r.offset for r in rows if r.offset > e.offset), None)
                    lost = sum(1 for r in rows if r.offset + r.size > size)
                    note = (f"; resuming at byte {nxt} from the index" if nxt is not None and nxt < size else
                            "; no index row after it" if rows else "; no index to recover the rest from")
                    errors.add(e.reason, f"{e}{note}" + (f" ({lost} indexed samples lie past the end)" if lost else ""))
                    if nxt is None or nxt >= size:
                        done = True
                    else:
                        start = nxt
                if done:
                    if hashing is not None:
                        read.sha256 = hashing.hexdigest()  # type: ignore[union-attr]
                    return
            except (OSError, storage.StorageError) as e:  # a read that failed past its retries
                errors.add("unreadable_shard", f"{where}: read failed ({e})")
                return


class _NotAFile(OSError):
    pass


def _open_shard(path: str | os.PathLike) -> tuple[BinaryIO, int]:
    """An open shard and its size: a local regular file, or a remote object read in ranged blocks."""
    if storage.is_remote(path):
        size = storage.size_of(path)
        return storage.open_binary(path, size=size), size
    if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO or a device would block or never end
        raise _NotAFile(path)
    f = open(path, "rb", buffering=1 << 20)
    return f, os.fstat(f.fileno()).st_size


def iter_shard(path: str | os.PathLike, *, errors: OnError = None, with_seg: bool = True,
               skip: int = 0, stored: bool = False) -> Iterator[dict[str, Any]]:
    """Decoded samples of one shard; corrupt samples and damaged tar structure are skipped and logged, counted
    into ``errors``, or raised (``errors="raise"``): see the module docstring.

    ``skip`` sample groups at the start are passed over (they are still parsed and counted if corrupt);
    ``stored`` as in :func:`scan_shard`.
    """
    if errors == "raise":
        sink: ReadErrors = _RaiseOnError()
    elif errors is None:
        sink = ReadErrors()
    elif isinstance(errors, ReadErrors):
        sink = errors
    else:
        raise TypeError(f"errors= must be None, 'raise' or a ReadErrors, got {errors!r}")
    try:
        for i, s in enumerate(scan_shard(path, errors=sink, with_seg=with_seg, stored=stored)):
            if i >= skip and s.sample is not None:
                yield s.sample
    finally:  # also when the caller stops early: what was skipped up to there is still said
        if errors is None and sink.total:
            log.warning("%s: skipped %s (pass errors=ReadErrors() to count them, errors='raise' to stop)",
                        storage.display(path), sink.summary())


def shard_paths(path: str | os.PathLike) -> list[Path | str]:
    d = resolve_set_dir(path)
    m = load_manifest(d)
    return [storage.join(d, s["path"]) for s in m["shards"]]


def iter_samples(path: str | os.PathLike, *, errors: OnError = None, with_seg: bool = True,
                 storage_options: dict[str, Any] | None = None) -> Iterator[dict[str, Any]]:
    """Every sample of a converted set (a set directory, its manifest.json, or their URL), in shard order.

    A sample that cannot be read is skipped and logged once per shard (``errors=None``), counted into a
    :class:`ReadErrors`, or raised (``errors="raise"``): see the module docstring.
    ``storage_options``: fsspec options for a URL (an endpoint, ``anon``...), on top of the environment's."""
    if storage_options and storage.is_remote(path):
        storage.register(str(resolve_set_dir(path)), storage_options)
    for sp in shard_paths(path):
        yield from iter_shard(sp, errors=errors, with_seg=with_seg)
