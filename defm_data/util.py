"""Small helpers every layer uses: a stable 64-bit hash, atomic file writes, batching. Standard library only.

The hash is blake2b with an 8-byte digest read little-endian: stable across platforms, Python versions and
processes (unlike ``hash()``), so every decision made from it (curation, splits, plan order, seeds) is
reproducible byte for byte. Callers keep their own input encodings (``f"{seed}:{key}"``, ``repr(...)``), which
the sets already written depend on.
"""
from __future__ import annotations

import contextlib
import hashlib
import itertools
import os
from pathlib import Path
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def hash64(text: str) -> int:
    """blake2b-64 of ``text`` (UTF-8) as an unsigned little-endian integer in [0, 2^64)."""
    return int.from_bytes(hashlib.blake2b(text.encode(), digest_size=8).digest(), "little")


def seeded_hash64(seed: int, key: str) -> int:
    """:func:`hash64` of ``"<seed>:<key>"``: the documented rule behind seeded subsampling and splits."""
    return hash64(f"{seed}:{key}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, tmp_name: str | None = None) -> Iterator[Path]:
    """A temporary path beside ``path`` (``tmp_name``, default ``<name>.part``) to write to; renamed over ``path``
    when the block succeeds, removed when it raises. A reader never sees a half-written file under the final name."""
    final = Path(path)
    tmp = final.with_name(tmp_name or final.name + ".part")
    try:
        yield tmp
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False,
                       tmp_name: str | None = None) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename (``fsync`` first when asked)."""
    with atomic_path(path, tmp_name) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            if fsync:
                f.flush()
                os.fsync(f.fileno())


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = False,
                      tmp_name: str | None = None) -> None:
    atomic_write_bytes(path, text.encode(), fsync=fsync, tmp_name=tmp_name)


def batched(items: Iterable[T], n: int) -> Iterator[list[T]]:
    """Consecutive lists of ``n`` items (the last one shorter) of ``items``."""
    if n < 1:
        raise ValueError(f"batch size must be >= 1, got {n}")
    it = iter(items)
    while batch := list(itertools.islice(it, n)):
        yield batch


def path_problem(path: str | os.PathLike) -> str:
    """What stands in the way of ``path``, as words that follow it ("x does not exist", "x is a file"), for a
    message that must not say "does not exist" of a file that does: a dangling link, a folder that may not be
    entered, a file where a folder was expected."""
    p = Path(path)
    try:
        os.stat(p)
    except FileNotFoundError:
        if os.path.islink(p):
            return f"is a link to {os.readlink(p)}, which does not exist"
        return "does not exist"
    except PermissionError:
        return "cannot be reached (permission denied)"
    except NotADirectoryError:
        return "cannot exist: a part of its path is a file, not a folder"
    except OSError as e:
        return f"cannot be reached ({e.strerror or e})"
    if p.is_dir():
        return "is a folder"
    return "is a file" if p.is_file() else "is not a regular file or folder"
