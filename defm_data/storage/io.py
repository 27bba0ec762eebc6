"""One entry point for readers: the same calls for a local path and a URL.

Local paths (and ``file://``) go straight to the operating system, as before; URLs go through :mod:`.fs`.
Small metadata objects (``manifest.json``, ``index.parquet``) are read from the node-local copy of
:mod:`.meta`; shards are streamed in ranged blocks.
"""
from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import BinaryIO

from . import fs, meta
from .urls import is_remote, local_path


def open_binary(location: str | os.PathLike, *, size: int | None = None) -> BinaryIO:
    """A sequential binary reader (a local file, or a remote object fetched in ranged blocks)."""
    if is_remote(location):
        return io.BufferedReader(fs.RangeStream(os.fspath(location), size), buffer_size=1 << 20)  # type: ignore[return-value]
    return open(local_path(location), "rb")


def exists(location: str | os.PathLike) -> bool:
    return fs.exists(os.fspath(location)) if is_remote(location) else local_path(location).exists()


def size_of(location: str | os.PathLike) -> int:
    """The object's size in bytes (FileNotFoundError / ObjectNotFound when missing)."""
    if is_remote(location):
        n = fs.info(os.fspath(location))["size"]
        return -1 if n is None else int(n)
    return local_path(location).stat().st_size


def sha256(location: str | os.PathLike, *, size: int | None = None) -> str:
    if is_remote(location):
        return fs.sha256_of(os.fspath(location), size)
    h = hashlib.sha256()
    with open(local_path(location), "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def local_copy(location: str | os.PathLike) -> Path:
    """A local path holding the object: the path itself, or the node's cached copy of a remote object."""
    return meta.fetch_cached(os.fspath(location)) if is_remote(location) else local_path(location)


def read_text(location: str | os.PathLike) -> str:
    return local_copy(location).read_text()
