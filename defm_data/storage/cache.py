"""A node-local cache of whole shards with a byte limit, shared by every rank and DataLoader worker of a node.

* A shard is downloaded once: a per-shard file lock makes every other process wait for the first download.
* Space is reserved before a download starts: under the cache-wide lock, least-recently-used shards are evicted
  until the cached shards plus every download in progress (each a ``.partial`` file already sized to its full
  length) fit in the limit with the new one. Apparent sizes are what is counted, so the folder never holds more
  than ``limit_bytes``; a reader that still has an evicted shard open keeps its blocks until its read returns,
  which is what the documented bound "limit plus one shard" allows for.
* A download is written to ``.partial``, fsynced and renamed, so a complete-looking shard is always complete;
  leftovers of a killed process are removed (their lock is free) the next time space is made.
* Recency is the file's mtime, refreshed at most once a second per shard and process.
* A cached copy is the copy of one version of the object, never of the URL alone: its name carries the sha256
  the set's manifest records for the shard (checked while downloading), or, where the caller knows none, the
  store's ETag. A set replaced under the same URLs is therefore fetched anew, never served from the old copies.
"""
from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

from . import fs
from .errors import StorageError
from .locks import file_lock, is_locked
from .urls import basename, display

DEFAULT_CACHE_BYTES = 64 << 30
_TOUCH_EVERY_S = 1.0
_MAX_WAIT_S = 600.0


def parse_bytes(text: str | int) -> int:
    """``"200G"``, ``"512M"``, ``"1.5T"`` or an int → bytes (binary units)."""
    if isinstance(text, int):
        return text
    t = str(text).strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}.get(t[-1:], 1)
    try:
        return int(float(t[:-1] if mult > 1 else t) * mult)
    except ValueError:
        raise StorageError(f"cache size {text!r}: expected bytes or a number with K, M, G or T") from None


def default_cache_dir() -> Path:
    env = os.environ.get("DEFM_SHARD_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "shards"


class ShardCache:
    """Whole shards on local disk; :meth:`ensure` returns the local path of a shard URL, downloading it once."""

    def __init__(self, root: str | os.PathLike | None = None, limit_bytes: int | str | None = None):
        self.root = Path(root) if root is not None else default_cache_dir()
        env = os.environ.get("DEFM_SHARD_CACHE_BYTES")
        self.limit = parse_bytes(limit_bytes if limit_bytes is not None else (env or DEFAULT_CACHE_BYTES))
        self.root.mkdir(parents=True, exist_ok=True)
        self._touched: dict[Path, float] = {}
        self.downloads = 0
        self.downloaded_bytes = 0

    def path_for(self, url: str, version: str) -> Path:
        """The cached copy of ``version`` (a sha256 or an ETag) of the object at ``url``."""
        key = hashlib.sha256(f"{url}\n{version}".encode()).hexdigest()[:32]
        return self.root / f"{key}-{basename(url)}"

    def ensure(self, url: str, size: int | None = None, sha256: str | None = None) -> Path:
        """The cached copy of ``url`` (``size`` bytes when known), downloaded and made room for if missing.

        ``sha256``: the content the caller's manifest records; the copy is of that content or the download is
        refused (:class:`~defm_data.storage.errors.ObjectChanged`). Without it, the object's current ETag (one
        HEAD) names the version."""
        if sha256 is None:
            meta = fs.info(url)
            if not meta.get("etag"):
                raise StorageError(f"{display(url)}: the store reports no ETag and no sha256 was given, so a cached "
                                   "copy could not be told from an older version (use ranged reads)")
            version, size = f"etag:{meta['etag']}", meta["size"] if size is None else size
        else:
            version = f"sha256:{sha256}"
        p = self.path_for(url, version)
        if self._complete(p, size):
            self._touch(p)
            return p
        with file_lock(p.with_name(p.name + ".lock")):
            if self._complete(p, size):
                self._touch(p)
                return p
            if size is None:
                size = fs.info(url)["size"]
            if size is None:
                raise StorageError(f"{display(url)}: the store does not report the object's size")
            if size > self.limit:
                raise StorageError(f"{display(url)}: a {size}-byte shard does not fit a shard cache of "
                                   f"{self.limit} bytes (raise DEFM_SHARD_CACHE_BYTES or use ranged reads)")
            partial = p.with_name(p.name + ".partial")
            waited = 0.0
            while True:
                with file_lock(self.root / ".cache.lock"):
                    if self._make_room(size, keep=p):
                        with open(partial, "wb") as f:  # reserve the full size now: later reservations count it
                            f.truncate(size)
                        break
                if waited > _MAX_WAIT_S:  # other downloads hold the space for that long: something is stuck
                    raise StorageError(f"{display(url)}: no room in the shard cache {self.root} for "
                                       f"{_MAX_WAIT_S:.0f} s (limit {self.limit} bytes)")
                time.sleep(0.05)  # other processes' downloads hold the space; they finish or die soon
                waited += 0.05
            try:
                got = fs.download(url, partial, size=size, sha256=sha256)
                if got != size:
                    raise StorageError(f"{display(url)}: downloaded {got} bytes, expected {size}")
                os.replace(partial, p)
            finally:
                partial.unlink(missing_ok=True)
            self.downloads += 1
            self.downloaded_bytes += size
            return p

    def used_bytes(self) -> int:
        return sum(sz for _, sz, _ in self._entries(include_partial=True))

    def _complete(self, p: Path, size: int | None) -> bool:
        try:
            st = p.stat()
        except FileNotFoundError:
            return False
        return size is None or st.st_size == size

    def _touch(self, p: Path) -> None:
        now = time.monotonic()
        if now - self._touched.get(p, -1e9) >= _TOUCH_EVERY_S:
            self._touched[p] = now
            try:
                os.utime(p)
            except FileNotFoundError:
                pass

    def _entries(self, *, include_partial: bool) -> list[tuple[float, int, Path]]:
        out = []
        for e in os.scandir(self.root):
            name = e.name
            if name.startswith(".") or name.endswith(".lock") or name.endswith(".tmp"):
                continue
            if name.endswith(".partial") and not include_partial:
                continue
            try:
                st = e.stat()
            except FileNotFoundError:
                continue
            out.append((st.st_mtime, st.st_size, Path(e.path)))
        return out

    def _make_room(self, need: int, *, keep: Path) -> bool:
        """Evict LRU shards until cached + reserved + ``need`` <= limit (caller holds the cache lock); False when
        the downloads of other processes alone leave no room yet."""
        entries = self._entries(include_partial=True)
        for mt, sz, p in list(entries):  # a .partial whose download lock is free was left by a dead process
            if p.name.endswith(".partial") and not is_locked(p.with_name(p.name[:-len(".partial")] + ".lock")):
                p.unlink(missing_ok=True)
                entries.remove((mt, sz, p))
        used = sum(sz for _, sz, _ in entries)
        for _, sz, p in sorted(e for e in entries if not e[2].name.endswith(".partial") and e[2] != keep):
            if used + need <= self.limit:
                break
            p.unlink(missing_ok=True)
            self._touched.pop(p, None)
            used -= sz
        return used + need <= self.limit
