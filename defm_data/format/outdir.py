"""Output folders of sets: what a command may write into, the lock that keeps writers apart, and what it may delete.

One mechanism for ``convert`` and ``shard``:

* :func:`check_separate` refuses an output that is, contains or lies inside any input (links resolved), before
  anything is touched;
* :func:`inspect_output` says what a folder holds: nothing, a finished set, an unfinished conversion, or files of
  someone else (refused, naming them);
* :func:`owned_files` are the only files ever removed: those the set's own manifest, unit records and plan name
  (plus this tool's temporary files and lock);
* a replacement is built in :func:`staging_dir` beside the old set and moved in by :func:`swap_in` once complete,
  so a failed ``--overwrite`` leaves the old set as it was;
* :class:`OutputLock` is an ``fcntl`` record lock on ``<out>/.defm-lock`` over the byte range of the work units a
  process writes: two runs over the same units are refused (with the holder's pid), ``--part i/N`` runs over
  disjoint slices share the folder. The kernel drops the lock when its process dies, so a crash or ``kill -9``
  leaves no stale lock behind.
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import struct
import sys
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePath, PurePosixPath
from typing import Callable, Iterable, Iterator

from .. import storage
from ..errors import DefmError
from .bounded import ParseError, load_json
from .limits import max_manifest_bytes
from .manifest import FORMAT_NAME, INDEX_NAME, MANIFEST_NAME, atomic_write_bytes

PLAN_DIR = ".plan"
UNITS_DIR = "units"
LOCK_NAME = ".defm-lock"
STAGING_SUFFIX = ".defm-staging"
#: written into a staging folder when it is made: its shards are ours even before a manifest names them
STAGING_MARKER = ".defm-staging"
_SINK_SHARD = re.compile(r"[A-Za-z0-9_-]+-\d{4}\.tar")
PLAN_FILES = ("plan.json", "items.txt", "inputs.json")
UNIT_FILE = re.compile(r"unit-(\d{6})\.(json|parquet)")
#: names no other program would give a file and that this tool writes and renames: ``.<name>.tmp``
_TEMP = re.compile(r"\..+\.tmp")


class OutputError(DefmError):
    """An output folder that may not be written as asked (overlaps an input, holds other files, is locked, ...)."""


class OutputBusy(OutputError):
    """Another process holds the lock on the units this run would write."""


# ---------------------------------------------------------------------------------------------------------
# inputs and outputs apart

def _real(p: str | os.PathLike) -> tuple[str, PurePath]:
    """Where ``p`` is, comparable with another location: a local path resolved through links, or a URL's
    scheme and path (only locations of the same kind can overlap)."""
    if storage.is_remote(p):
        scheme, rest = os.fspath(p).rstrip("/").split("://", 1)
        return scheme, PurePosixPath("/" + rest)
    return "", Path(os.path.realpath(os.fspath(p)))


def check_separate(out: str | os.PathLike, inputs: Iterable[str | os.PathLike], *, flag: str = "--out") -> None:
    """Refuse an output that is, contains or lies inside one of ``inputs`` (both resolved through links)."""
    (ko, ro), where = _real(out), storage.display(out)
    for inp in inputs:
        ki, ri = _real(inp)
        if ki != ko:
            continue
        if ro == ri:
            raise OutputError(f"{where}: {flag} is the input {storage.display(inp)} itself; choose a new folder for "
                              "the output")
        if ri in ro.parents:
            raise OutputError(f"{where}: {flag} lies inside the input {storage.display(inp)} (its files would become "
                              "inputs); choose a folder outside it")
        if ro in ri.parents:
            raise OutputError(f"{where}: {flag} contains the input {storage.display(inp)}; choose a folder that "
                              "does not")


# ---------------------------------------------------------------------------------------------------------
# what a folder holds

@dataclass(frozen=True)
class OutputState:
    kind: str  # missing | empty | finished | unfinished | foreign
    detail: str = ""


def _load_json(p: Path) -> dict | None:
    try:
        data = load_json(p, max_bytes=max_manifest_bytes(), what="set file")
    except ParseError:
        return None
    return data if isinstance(data, dict) else None


def _our_manifest(d: Path) -> dict | None:
    m = _load_json(d / MANIFEST_NAME)
    return m if m is not None and m.get("format") == FORMAT_NAME else None


def describe_entries(d: Path, limit: int = 5) -> str:
    """``3 entries: a.jpg, notes/, x.txt`` — what a folder holds, for a refusal."""
    try:
        names = sorted(e.name + ("/" if e.is_dir(follow_symlinks=False) else "") for e in os.scandir(d))
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    shown = ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")
    return f"{len(names)} entr{'y' if len(names) == 1 else 'ies'}: {shown}"


def inspect_output(d: str | os.PathLike) -> OutputState:
    d = Path(d)
    if not d.exists() and not d.is_symlink():
        return OutputState("missing")
    if not d.is_dir():
        raise OutputError(f"{d}: exists and is not a folder")
    try:
        entries = [e for e in os.listdir(d) if e not in (LOCK_NAME, STAGING_MARKER)]
    except OSError as e:
        raise OutputError(f"{d}: cannot list the folder ({e.strerror or e})") from None
    if not entries:
        return OutputState("empty")
    if _our_manifest(d) is not None:
        return OutputState("finished")
    # a plan being written by a concurrent --part run may not have its plan.json yet: the folder is enough
    if (d / PLAN_DIR).is_dir() or (d / UNITS_DIR).is_dir() or (d / STAGING_MARKER).is_file():
        return OutputState("unfinished")
    return OutputState("foreign", describe_entries(d))


def refuse_foreign(d: str | os.PathLike, state: OutputState) -> None:
    """Refuse an output that holds someone else's files (a folder, or a prefix's ``display`` form)."""
    if state.kind == "foreign":
        raise OutputError(f"{d}: not empty and not a defm-data set ({state.detail}); nothing was changed. "
                          "Choose an empty or new " + ("prefix" if "://" in str(d) else "folder"))


# ---------------------------------------------------------------------------------------------------------
# what belongs to the set

def plain_name(name: object) -> str | None:
    """A file name a set may list: relative, inside the folder, no links out (``..``), else None."""
    if not isinstance(name, str) or not name or name.startswith("/") or "\\" in name:
        return None
    parts = name.split("/")
    return None if any(p in ("", ".", "..") for p in parts) else name


def named_by(record: object, *, index: bool = False) -> list[str]:
    """The plain names of the shards a manifest or unit record lists (and a manifest's index, with ``index``)."""
    if not isinstance(record, dict):
        return []
    shards = record.get("shards")
    names = [s.get("path") for s in shards if isinstance(s, dict)] if isinstance(shards, list) else []
    if index:
        names.append(record.get("index", INDEX_NAME))
    return [n for n in map(plain_name, names) if n]


def unit_shard_names(plan: object) -> Callable[[str], bool]:
    """Whether a name is a shard (or its temporary file) of one of the units of ``plan`` (a loaded ``plan.json``):
    a unit's shards exist before the record that names them, so a crash can leave some that nothing else names."""
    spec = plan.get("spec") if isinstance(plan, dict) else None
    source = str(spec.get("source", "")) if isinstance(spec, dict) else ""
    try:
        num_units = int(plan.get("num_units") or 0)  # type: ignore[union-attr]
    except (TypeError, ValueError, AttributeError):
        num_units = 0
    if not source or not re.fullmatch(r"[A-Za-z0-9_-]+", source) or num_units <= 0:
        return lambda name: False
    pattern = re.compile(rf"\.?{re.escape(source)}-(\d{{6}})-\d{{4}}\.tar(\.tmp)?")

    def matches(name: str) -> bool:
        m = pattern.fullmatch(name)
        return m is not None and int(m.group(1)) < num_units

    return matches


def owned_files(d: str | os.PathLike) -> list[str]:
    """Paths (relative to ``d``) of the files this tool wrote into the set at ``d``, as its own records name them:
    the manifest, its index and shards; every unit record of the plan, its index rows and shards; the plan; the
    shards and temporary files of units that crashed before their record; the lock. Nothing else is ever listed."""
    d = Path(d)
    out: set[str] = set()
    man = _our_manifest(d)
    if man is not None:
        out.add(MANIFEST_NAME)
        out.update(named_by(man, index=True))
    out.update(f"{PLAN_DIR}/{n}" for n in PLAN_FILES if (d / PLAN_DIR / n).exists())
    is_unit_shard = unit_shard_names(_load_json(d / PLAN_DIR / "plan.json"))
    out.update(name for name in os.listdir(d) if is_unit_shard(name))
    units = d / UNITS_DIR
    if units.is_dir():
        for name in os.listdir(units):
            if UNIT_FILE.fullmatch(name) or _TEMP.fullmatch(name):
                out.add(f"{UNITS_DIR}/{name}")
            if name.endswith(".json") and UNIT_FILE.fullmatch(name):
                out.update(named_by(_load_json(units / name)))
    for sub in ("", PLAN_DIR):  # this tool's temporary files: ``.<name>.tmp``, renamed when complete
        folder = d / sub if sub else d
        if folder.is_dir():
            out.update(f"{sub}/{n}" if sub else n for n in os.listdir(folder) if _TEMP.fullmatch(n))
    if (d / STAGING_MARKER).is_file():
        out.add(STAGING_MARKER)
        out.update(n for n in os.listdir(d) if _SINK_SHARD.fullmatch(n) or n == INDEX_NAME)
    if (d / LOCK_NAME).exists():
        out.add(LOCK_NAME)
    real = os.path.realpath(d)
    # only regular files really inside the folder: a listed name reached through a linked sub-folder, or that is
    # itself a link, is left alone (deleting through it would touch what the link points at)
    return sorted(p for p in out if (d / p).is_file() and os.path.realpath(d / p) == os.path.join(real, p))


def remove_owned(d: str | os.PathLike, *, keep_lock: bool = True) -> list[str]:
    """Delete :func:`owned_files` of ``d`` (the manifest first, so the folder stops being a finished set at once)
    and the bookkeeping folders if that leaves them empty. Everything else in ``d`` stays. Returns what went."""
    d = Path(d)
    files = owned_files(d)
    order = sorted(files, key=lambda p: (p != MANIFEST_NAME, p))
    removed = []
    for rel in order:
        if keep_lock and rel == LOCK_NAME:
            continue
        (d / rel).unlink(missing_ok=True)
        removed.append(rel)
    for sub in (UNITS_DIR, PLAN_DIR):
        try:
            (d / sub).rmdir()
        except OSError:
            pass  # absent, or holds files that are not ours
    return removed


# ---------------------------------------------------------------------------------------------------------
# building beside, then swapping in

def staging_dir(out: str | os.PathLike) -> Path:
    """Where a replacement for the set at ``out`` is built: a hidden sibling, the same for every run, so an
    interrupted ``--overwrite`` resumes there."""
    out = Path(out)
    return out.parent / f".{out.name}{STAGING_SUFFIX}"


def prepare_staging(staging: Path, *, keep_unfinished: bool) -> None:
    """An empty (or, with ``keep_unfinished``, a resumable) staging folder; only our own files are cleared."""
    state = inspect_output(staging)
    refuse_foreign(staging, state)
    if state.kind == "finished" or (state.kind == "unfinished" and not keep_unfinished):
        remove_owned(staging)
        refuse_foreign(staging, inspect_output(staging))
    make_dir(staging)
    marker = staging / STAGING_MARKER
    if not marker.exists():
        marker.write_text("a set being built by defm-data; moved into place when complete\n")


def swap_in(staging: Path, out: Path) -> None:
    """Replace the set at ``out`` by the complete set in ``staging``: remove the old set's own files (manifest
    first) and move the new ones in (manifest last). Files in ``out`` that are not the old set's stay; one that
    a new file would replace is refused before anything is removed."""
    new = [p for p in owned_files(staging) if p not in (LOCK_NAME, STAGING_MARKER)]
    if MANIFEST_NAME not in new:
        raise OutputError(f"{staging}: the new set has no manifest; {out} was left as it was")
    make_dir(out)
    old = set(owned_files(out))
    clash = [p for p in new if (out / p).exists() and p not in old]
    if clash:
        raise OutputError(f"{out / clash[0]}: not a file of the old set, and the new set has a file of that name; "
                          f"{out} was left as it was (the new set is in {staging})")
    remove_owned(out)
    for rel in sorted(new, key=lambda p: (p == MANIFEST_NAME, p)):
        target = out / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging / rel, target)
    remove_owned(staging, keep_lock=False)
    try:
        staging.rmdir()
    except OSError:
        pass  # something not ours was put there; leave it


def shared_write(path: str | os.PathLike, data: bytes) -> None:
    """Write a file that several ``--part`` processes may write at once (the plan, the final manifest and index):
    each through a temporary name of its own, then an atomic rename, so the last complete copy wins and no
    writer finds its temporary file taken by another."""
    path = Path(path)
    atomic_write_bytes(path, data, tmp_name=f".{path.name}.{os.getpid()}.tmp")


def shared_write_json(path: str | os.PathLike, obj: object) -> None:
    shared_write(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


@contextmanager
def writing(where: str | os.PathLike) -> Iterator[None]:
    """Turn a failure to write our own output (a full disk, a lost permission, a read-only mount) into one clear
    :class:`OutputError` naming the file; the work committed so far stays, and a rerun resumes from it."""
    try:
        yield
    except OSError as e:
        if isinstance(e, (BlockingIOError, InterruptedError)):
            raise
        name = e.filename or where
        raise OutputError(f"{name}: cannot write ({e.strerror or e}); what was finished is kept: fix this and "
                          "rerun the same command to resume") from e


def make_dir(d: Path) -> None:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{d}: cannot create the folder ({e.strerror or e})") from None
    if not os.access(d, os.W_OK | os.X_OK):
        raise OutputError(f"{d}: the folder is not writable")


# ---------------------------------------------------------------------------------------------------------
# one writer per unit

_NO_LOCKS = frozenset({errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS})


class OutputLock:
    """An exclusive ``fcntl`` lock on bytes ``[first, last)`` of ``<folder>/.defm-lock`` (``last=None``: all of
    it). Work unit ``u`` is byte ``u``, so runs over overlapping units conflict and ``--part`` slices do not.

    ``wait=True`` waits for the holder instead of refusing: for a short step that parts take in turn (whichever
    finishes last completes the set's manifest, and two must not do it at once)."""

    def __init__(self, folder: str | os.PathLike, first: int = 0, last: int | None = None, *, what: str = "run",
                 wait: bool = False):
        self.folder = Path(folder)
        self.first, self.last, self.what, self.wait = first, last, what, wait
        self._fd: int | None = None

    def __enter__(self) -> "OutputLock":
        make_dir(self.folder)
        path = self.folder / LOCK_NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise OutputError(f"{path}: cannot create the lock file ({e.strerror or e})") from None
        length = 0 if self.last is None else max(1, self.last - self.first)
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | (0 if self.wait else fcntl.LOCK_NB), length, self.first)
        except OSError as e:
            if e.errno in _NO_LOCKS:  # e.g. NFS without a lock daemon: convert, but say what is not guarded
                warnings.warn(f"{path}: the file system does not support locks ({e.strerror}); a second run into "
                              "this folder at the same time would not be detected", stacklevel=2)
                self._fd = fd
                return self
            holder = _holder(fd, self.first, length)
            os.close(fd)
            if e.errno not in (errno.EACCES, errno.EAGAIN):
                raise OutputError(f"{path}: cannot lock ({e.strerror or e})") from None
            who = f"process {holder}" if holder else "another process"
            raise OutputBusy(f"{self.folder}: {who} is writing this set ({self.what} refused); wait for it to "
                             "finish, or stop it and rerun") from None
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # releases the lock
            self._fd = None


#: the byte of ``.defm-lock`` that the one process writing a set's final files holds (beyond any unit's byte)
FINALIZE_BYTE = 1 << 40


@contextmanager
def finalizing(folder: str | os.PathLike) -> Iterator[None]:
    """Held while a set's index and manifest are written from its finished units: two ``--part`` runs that
    finish together take turns (the second finds the manifest written and leaves it). Waits; it does not refuse."""
    path = Path(folder) / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX, 1, FINALIZE_BYTE)
        except OSError as e:
            if e.errno not in _NO_LOCKS:
                raise
        yield
    finally:
        os.close(fd)


def _holder(fd: int, start: int, length: int) -> int | None:
    """The pid holding a conflicting lock (``F_GETLK``), where the platform's ``struct flock`` layout is known."""
    layout = {"linux": "hhqqi4x"}.get(sys.platform) or ("qqihh" if sys.platform == "darwin" else None)
    if layout is None:
        return None
    try:
        if layout.startswith("hh"):
            arg = struct.pack(layout, fcntl.F_WRLCK, os.SEEK_SET, start, length, 0)
            pid = struct.unpack(layout, fcntl.fcntl(fd, fcntl.F_GETLK, arg))[4]
        else:
            arg = struct.pack(layout, start, length, 0, fcntl.F_WRLCK, os.SEEK_SET)
            pid = struct.unpack(layout, fcntl.fcntl(fd, fcntl.F_GETLK, arg))[2]
    except OSError:
        return None
    return pid or None
