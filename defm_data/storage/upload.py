"""Writing a set to object storage: build it in a local staging folder, then upload in commit order.

Objects become visible under their final names only when complete (a single PUT or a completed multipart upload
is atomic in S3, GCS and Azure Blob), so the order of uploads is the whole protocol: a unit's shards and index
rows, then its record (the commit marker), and the set's ``index.parquet`` before its ``manifest.json``. A reader
never sees a manifest whose shards are missing, and a rerun after ``kill -9`` re-uploads every unit that has no
remote record from the same deterministic bytes.
"""
from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterable, Sequence

from . import fs
from .urls import join

UPLOAD_CONCURRENCY = 8


def staging_dir(url: str) -> Path:
    """The local folder where a set bound for ``url`` is built (``$DEFM_STAGING``, else the user cache)."""
    root = Path(os.environ.get("DEFM_STAGING") or Path.home() / ".cache" / "defm-data" / "staging")
    d = root / hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]
    d.mkdir(parents=True, exist_ok=True)
    return d


def upload_group(local_dir: Path, url: str, names: Sequence[str], *, concurrency: int = UPLOAD_CONCURRENCY) -> None:
    """Upload ``local_dir/name`` to ``url/name`` for every name, concurrently; returns when all are stored."""
    if not names:
        return
    with ThreadPoolExecutor(max_workers=max(1, min(concurrency, len(names)))) as pool:
        for f in [pool.submit(fs.put_file, local_dir / n, str(join(url, n))) for n in names]:
            f.result()


def upload_in_order(local_dir: Path, url: str, groups: Iterable[Sequence[str]]) -> None:
    """Each group completes before the next starts (shards, then the record that commits them)."""
    for g in groups:
        upload_group(local_dir, url, list(g))

