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
import os
import re
import time
from pathlib import Path

import numpy as np

from ..storage.cache import parse_bytes

log = logging.getLogger("defm_data.stream")

FIELDS = ("file", "offset", "size", "keyhash")
COMPLETE = "complete"
DEFAULT_CACHE_BYTES = 16 << 30
#: a folder without its marker may be another process's write in progress; after this long it is a crash's
INCOMPLETE_AFTER_S = 3600.0
_ENTRY = re.compile(r"[0-9a-f]{32}")
_OURS = re.compile(rf"{COMPLETE}|({'|'.join(FIELDS)})\.npy|\.({'|'.join(FIELDS)})\.\d+\.tmp\.npy")


def default_root() -> Path:
    env = os.environ.get("DEFM_STREAM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "stream-index"


def budget_bytes() -> int:
    env = os.environ.get("DEFM_STREAM_CACHE_BYTES")
    return parse_bytes(env) if env else DEFAULT_CACHE_BYTES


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
        arrs = {k: np.load(d / f"{k}.npy", mmap_mode="r") for k in FIELDS}
    except (OSError, ValueError):
        return None
    if not all(len(a) == n for a in arrs.values()):
        return None
    try:
        os.utime(marker)  # its last use, for the budget
    except OSError:
        pass  # a read-only cache is still a cache
    return arrs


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
        prune(d.parent, keep=d)
    except OSError as e:
        log.warning("stream index cache %s: could not remove old indexes (%s)", d.parent, e)
    return True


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
    return removed
