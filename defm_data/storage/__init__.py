"""Sets on object storage and HTTP: ``s3://``, ``gs://``, ``az://`` (read and write) and ``https://`` (read only).

The bottom layer beside :mod:`defm_data.format`: it imports nothing of defm_data but :mod:`defm_data.errors`.
fsspec is the one storage layer (s3fs, gcsfs and adlfs are the ``remote`` extra); plain paths and ``file://``
are local and unchanged.

* :mod:`.urls` — recognising, joining and printing locations (URLs stay strings; printing strips credentials).
* :mod:`.options` — storage options from the environment, ``--storage-option`` and per-prefix registrations.
* :mod:`.redact` — credentials never reach a message, a log record or a file.
* :mod:`.retry` — exponential backoff with full jitter for transient errors, counted.
* :mod:`.fs` — ranged and whole reads, stat/ETag, listings, uploads and deletes through fsspec.
* :mod:`.io` — the calls readers use for any location (``open_binary``, ``exists``, ``size_of``, ``sha256``,
  ``local_copy``).
* :mod:`.meta` — manifest and index fetched once per node, keyed by ETag.
* :mod:`.cache` — the node-local shard cache (byte limit, LRU, atomic rename, a lock per shard).
* :mod:`.reader` — the two read modes (ranged GETs with a plan-driven prefetcher; cached shards).
* :mod:`.upload` — staging folders and uploads in commit order.
"""
from __future__ import annotations

from . import redact as _redact  # noqa: F401 - installs the log filters
from .errors import ObjectNotFound, ReadOnlyLocation, StorageError
from .io import exists, local_copy, open_binary, read_text, sha256, size_of
from .options import parse_option_args, register, set_cli_options
from .redact import redact
from .urls import basename, check_url, display, is_remote, join, local_path, parent

__all__ = ["ObjectNotFound", "ReadOnlyLocation", "StorageError", "exists", "local_copy", "open_binary",
           "read_text", "sha256", "size_of", "parse_option_args", "register", "set_cli_options", "redact",
           "basename", "check_url", "display", "is_remote", "join", "local_path", "parent"]
