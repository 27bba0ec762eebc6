"""Where a set lives: a local path or a URL (``s3://``, ``gs://``, ``az://``, ``https://``, ``file://``).

A plain path and a ``file://`` URL are local and go through the operating system exactly as before; every other
scheme goes through fsspec. URLs are kept as strings: ``pathlib.Path`` would fold ``s3://b/k`` into ``s3:/b/k``.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

from .errors import StorageError
from .redact import display

_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://")
#: the canonical protocol of each scheme (the fsspec implementation that serves it)
PROTOCOLS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs", "az": "az", "abfs": "az", "abfss": "az",
             "http": "http", "https": "http"}
#: schemes served read-only (no listing, no writes)
READ_ONLY = {"http", "https"}


def scheme_of(location: str | os.PathLike) -> str | None:
    """The URL scheme (lower case), or None for a plain path."""
    m = _URL.match(os.fspath(location)) if isinstance(location, (str, os.PathLike)) else None
    return m.group(1).lower() if m else None


def is_remote(location: str | os.PathLike) -> bool:
    """True for a URL that fsspec serves (anything but a plain path or ``file://``)."""
    s = scheme_of(location)
    return s is not None and s != "file"


def protocol_of(url: str) -> str:
    s = scheme_of(url)
    if s is None or s == "file":
        return "file"
    try:
        return PROTOCOLS[s]
    except KeyError:
        raise StorageError(f"{display(url)}: unsupported URL scheme {s!r} "
                           f"(supported: {', '.join(sorted(PROTOCOLS))}, file:// and plain paths)") from None


def local_path(location: str | os.PathLike) -> Path:
    """A plain path or ``file://`` URL as a Path (``file://`` is only a spelling of a local path)."""
    if isinstance(location, Path):
        return location  # already local (a Path cannot spell a URL: it folds "//")
    s = os.fspath(location)
    if scheme_of(s) == "file":
        parts = urlsplit(s)
        if parts.netloc not in ("", "localhost"):
            raise StorageError(f"{display(s)}: file:// URLs name a local path (file:///abs/path)")
        return Path(unquote(parts.path))
    return Path(s)


def check_url(url: str) -> str:
    """Refuse URLs that would carry credentials or cannot name a folder; returns the URL without a trailing '/'."""
    parts = urlsplit(url)
    if parts.username is not None or parts.password is not None:
        raise StorageError(f"{display(url)}: credentials in a URL are refused (they would end up in logs and "
                           "manifests); use the standard environment variables or --storage-option")
    if parts.query or parts.fragment:
        raise StorageError(f"{display(url)}: a set URL cannot have a query or fragment (shards are named "
                           "relative to it)")
    protocol_of(url)
    if not parts.netloc:
        raise StorageError(f"{display(url)}: no bucket or host")
    return url.rstrip("/")


def join(base: str | os.PathLike, *names: str) -> str | Path:
    """``base / name`` for a Path, ``base + '/' + name`` for a URL (names are relative, '/'-separated)."""
    if is_remote(base):
        out = os.fspath(base).rstrip("/")
        for n in names:
            n = str(n).strip("/")
            if n:
                out = f"{out}/{n}"
        return out
    return local_path(base).joinpath(*names)


def basename(location: str | os.PathLike) -> str:
    s = os.fspath(location).rstrip("/")
    return s.rsplit("/", 1)[-1] if is_remote(s) else Path(s).name


def parent(location: str | os.PathLike) -> str | Path:
    if is_remote(location):
        s = os.fspath(location).rstrip("/")
        head, _, _ = s.rpartition("/")
        return head if not head.endswith(":/") else s
    return local_path(location).parent
