"""The node-local cache of stream indexes: a folder of ``.npy`` arrays per version of a source's sets.

Every DataLoader worker and rank of a node memory-maps the same folder instead of holding its own copy. A new
version of the sets (a reconversion, an edited index) gets a new folder, so the cache would only grow: 24 bytes
a sample make 1.4 GB per version of a 60 M-sample source. When a folder is written, the folders used the longest
ago are removed until the cache fits ``$DEFM_STREAM_CACHE_BYTES`` (default 16 GiB); a folder's last use is the
time of its ``complete`` marker, refreshed whenever it is loaded. The folder being written is never removed.

Only what this cache wrote is ever removed: a folder named as its key (32 hex digits), not a link, holding
nothing but the array files, their temporary files and the marker. Removing a folder that another process has
memory-mapped is safe (its mapping stays valid); a process that opens it later builds the index again.
"""
from __future__ import annotations

import logging
import mmap
import os
import re
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from ..storage.cache import parse_bytes
from ..storage.locks import file_lock

log = logging.getLogger("defm_data.stream")

FIELDS = ("file", "offset", "size", "keyhash")
COMPLETE = "complete"
DEFAULT_CACHE_BYTES = 16 << 30
#: a folder without its marker may be another process's write in progress; after this long it is a crash's
INCOMPLETE_AFTER_S = 3600.0
_ENTRY = re.compile(r"[0-9a-f]{32}")
LOCK = ".lock"
_OURS = re.compile(rf"{COMPLETE}|\{LOCK}|({'|'.join(FIELDS)})\.npy|\.({'|'.join(FIELDS)})\.\d+\.tmp\.npy")


def default_root() -> Path:
    env = os.environ.get("DEFM_STREAM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "stream-index"


def budget_bytes() -> int:
    env = os.environ.get("DEFM_STREAM_CACHE_BYTES")
    return parse_bytes(env) if env else DEFAULT_CACHE_BYTES


def is_complete(d: Path, n: int | None) -> bool:
    """Whether the folder ``d`` holds a finished index of ``n`` rows (None: any number) as its marker says,
    without mapping it."""
    try:
        rows = (d / COMPLETE).read_text().strip()
    except (OSError, UnicodeDecodeError):
        return False
    return rows.isdigit() and (n is None or rows == str(n))


#: the header ``np.save`` writes for a 1-d little-endian array, read without ``np.load``'s literal_eval
_NPY_HEADER = re.compile(rb"\{'descr': '(<[iu][48])', 'fortran_order': False, 'shape': \((\d+),\), \}")


def _map(path: Path) -> np.ndarray:
    """A read-only memory map of a 1-d ``.npy`` array: 4-5x cheaper than ``np.load(mmap_mode="r")``, which
    matters for a mixture of thousands of sources; any other header goes through ``np.load``."""
    with open(path, "rb") as f:
        head = f.read(256)
        m = _NPY_HEADER.match(head, 10) if head[:8] == b"\x93NUMPY\x01\x00" else None
        start = 10 + int.from_bytes(head[8:10], "little")
        dtype = np.dtype(m.group(1).decode()) if m else None
        if m is None or start > len(head) or os.fstat(f.fileno()).st_size != start + int(m.group(2)) * dtype.itemsize:
            return np.load(path, mmap_mode="r")
        if int(m.group(2)) == 0:
            return np.zeros(0, dtype)
        mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    return np.frombuffer(mapped, dtype=dtype, offset=start)


def load(d: Path, n: int | None) -> dict[str, np.ndarray] | None:
    """The memory-mapped arrays of the folder ``d`` when it is complete and has ``n`` rows (None: the rows its
    marker records, for an index filtered by a selection), else None."""
    marker = d / COMPLETE
    if not marker.exists():
        return None
    if n is None:
        try:
            n = int(marker.read_text().strip())
        except (OSError, ValueError):
            return None
    try:
        arrs = {k: _map(d / f"{k}.npy") for k in FIELDS}
    except (OSError, ValueError):
        return None
    if not all(len(a) == n for a in arrs.values()):
        return None
    try:
        os.utime(marker)  # its last use, for the budget
    except OSError:
        pass  # a read-only cache is still a cache
    return arrs


@contextmanager
def building(d: Path) -> Iterator[bool]:
    """Held by the one process of a node that builds the folder ``d``: every other rank and DataLoader worker
    that finds it empty waits here, then maps what the first one wrote. Yields False where ``d`` cannot be
    created (a read-only cache: each process keeps its own index in memory)."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        (d / LOCK).touch()
    except OSError as e:
        log.warning("stream index cache %s not writable (%s); keeping the index in memory", d, e)
        yield False
        return
    with file_lock(d / LOCK):
        yield True


def write(d: Path, arrs: dict[str, np.ndarray], n: int) -> bool:
    """Write the arrays into ``d`` (each through a temporary file, the marker last), then keep the cache within
    its budget; False when ``d`` is not writable."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        for k in FIELDS:
            tmp = d / f".{k}.{os.getpid()}.tmp.npy"
            np.save(tmp, arrs[k])
            os.replace(tmp, d / f"{k}.npy")
        (d / COMPLETE).write_text(f"{n}\n")
    except OSError as e:  # a read-only home is not an error: the caller keeps the index in memory
        log.warning("stream index cache %s not writable (%s); keeping the index in memory", d, e)
        return False
    try:
        _prune_when_over(d.parent, keep=d, added=sum(f.stat().st_size for f in d.iterdir()))
    except OSError as e:
        log.warning("stream index cache %s: could not remove old indexes (%s)", d.parent, e)
    return True


#: the cache's size as this process last measured it, per root: (monotonic time, bytes), plus what it wrote since
_measured: dict[Path, list[float]] = {}
#: how long a measurement stands (other processes write to the same cache meanwhile)
RESCAN_AFTER_S = 60.0


def _prune_when_over(root: Path, *, keep: Path, added: int) -> None:
    """:func:`prune` when the cache may be over its budget: after this process's own writes since it last
    measured the cache, or once that measurement is older than ``RESCAN_AFTER_S``. A mixture of thousands of
    sources builds thousands of indexes at start-up; scanning the whole cache after each one made that quadratic."""
    seen = _measured.get(root)
    if seen is not None:
        seen[1] += added
        if seen[1] <= budget_bytes() and time.monotonic() - seen[0] < RESCAN_AFTER_S:
            return
    prune(root, keep=keep)


def _entry(d: os.DirEntry) -> tuple[float, int, list[Path]] | None:
    """(last use, bytes, files) of a folder this cache wrote, or None for anything else."""
    if not _ENTRY.fullmatch(d.name) or not d.is_dir(follow_symlinks=False):
        return None
    files, size, newest, used = [], 0, 0.0, None
    for f in os.scandir(d.path):
        if not _OURS.fullmatch(f.name) or not f.is_file(follow_symlinks=False):
            return None  # something else is in there: not ours to remove
        st = f.stat(follow_symlinks=False)
        files.append(Path(f.path))
        size += st.st_size
        newest = max(newest, st.st_mtime)
        if f.name == COMPLETE:
            used = st.st_mtime
    if used is None and time.time() - newest < INCOMPLETE_AFTER_S:
        return None  # being written now
    return (used if used is not None else newest), size, files


def prune(root: Path, *, keep: Path, budget: int | None = None) -> list[Path]:
    """Remove the folders of ``root`` used the longest ago until the rest fit ``budget`` bytes (with ``keep``,
    which stays whatever its size); returns the folders removed."""
    budget = budget_bytes() if budget is None else budget
    entries, kept_bytes = [], 0
    for d in os.scandir(root):
        e = _entry(d)
        if e is None:
            continue
        if Path(d.path) == keep:
            kept_bytes += e[1]
        else:
            entries.append((e[0], Path(d.path), e[1], e[2]))
    total = kept_bytes + sum(e[2] for e in entries)
    removed = []
    for _, d, size, files in sorted(entries, key=lambda e: (e[0], e[1].name)):
        if total <= budget:
            break
        for f in files:
            f.unlink(missing_ok=True)
        total -= size
        try:
            d.rmdir()
        except OSError:
            continue  # a file appeared meanwhile: leave the folder
        removed.append(d)
    if removed:
        log.info("stream index cache %s: removed %d indexes used the longest ago (budget %d bytes)", root,
                 len(removed), budget)
    _measured[root] = [time.monotonic(), float(total)]
    return removed
