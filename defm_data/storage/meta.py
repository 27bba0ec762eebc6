"""``manifest.json`` and ``index.parquet`` of a remote set: fetched once per node, cached by ETag (or content hash).

The cache lives under ``$DEFM_REMOTE_CACHE`` (default ``~/.cache/defm-data/remote``), one folder per object URL.
Each read asks the store for the object's ETag (one HEAD); the copy of that version is downloaded at most once
per node (a file lock makes concurrent ranks and workers wait for the first download) and renamed into place
complete. A store without ETags is keyed by the sha256 of what was fetched.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from . import fs
from .locks import file_lock
from .urls import basename


def node_cache_root() -> Path:
    env = os.environ.get("DEFM_REMOTE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "defm-data" / "remote"


def _digest(text: str, n: int = 24) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def fetch_cached(url: str) -> Path:
    """A local, complete copy of the current version of a (small) remote object."""
    d = node_cache_root() / "meta" / _digest(url)
    d.mkdir(parents=True, exist_ok=True)
    name = basename(url)
    meta = fs.info(url)
    if meta["etag"]:
        target = d / f"{_digest(meta['etag'], 16)}-{name}"
        if _complete(target, meta["size"]):
            return target
        with file_lock(d / ".lock"):
            if not _complete(target, meta["size"]):
                tmp = d / f".{target.name}.{os.getpid()}.tmp"
                try:
                    fs.download(url, tmp, size=meta["size"])
                    os.replace(tmp, target)
                finally:
                    tmp.unlink(missing_ok=True)
                _drop_other_versions(d, keep=target, name=name)
        return target
    data = fs.read_bytes(url)
    target = d / f"sha-{hashlib.sha256(data).hexdigest()[:16]}-{name}"
    if not _complete(target, len(data)):
        tmp = d / f".{target.name}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, target)
    return target


def _complete(p: Path, size: int | None) -> bool:
    try:
        return p.stat().st_size == size if size is not None else p.exists()
    except FileNotFoundError:
        return False


def _drop_other_versions(d: Path, *, keep: Path, name: str) -> None:
    for p in d.glob(f"*-{name}"):
        if p != keep:
            p.unlink(missing_ok=True)
