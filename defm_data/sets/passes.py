"""Whole-set passes (``verify``, ``shard``, ``stats``) on many processes, on slices and on Ray, resumable.

A pass is a list of independent tasks, one per shard, in manifest order. :func:`run_pass` runs those of this
process's slice (``--part i/N``) that have no result yet, on the executor asked for
(:func:`defm_data.convert.executors.run_jobs`: this process and forked workers, or Ray tasks), and saves each
result as it arrives, in this process, into a :class:`Journal`: a folder of one small JSON file per finished task,
written atomically, so a run killed with ``kill -9`` resumes without redoing what was finished, and ``--part`` runs
on one shared folder add up to the whole pass. The journal is keyed by what the pass reads (the manifest's bytes,
the options): a pass over a changed set starts again.

What a task returns must not depend on where it ran, so every way of running a pass gives the same result.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol, Sequence

from .. import storage
from ..convert.executors import check_executor, run_jobs
from ..convert.plan import parse_part
from ..errors import DefmError
from ..format.manifest import atomic_write_json
from ..format.outdir import OutputLock, make_dir
from ..storage.locks import file_lock
from ..util import atomic_write_bytes

PASS_FILE = "pass.json"
MERGE_LOCK = ".merge-lock"
#: a pass shows its progress bar once it has run this long (a short one prints nothing but its result)
BAR_DELAY_S = 1.0
_RESULT = re.compile(r"t-(\d{6,})\.json")


class PassError(DefmError):
    pass


@dataclass(frozen=True)
class PassOptions:
    """Where a pass runs: ``workers`` local processes (this one included), or ``executor="ray"`` (one CPU a task,
    at ``ray_address``, ``RAY_ADDRESS`` or a local Ray); ``part="i/N"``: only slice ``i`` of ``N`` of the tasks."""

    workers: int = 1
    part: str | None = None
    executor: str = "local"
    ray_address: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise PassError(f"--workers must be at least 1, got {self.workers}")
        check_executor(self.executor)
        parse_part(self.part)

    def task_range(self, n: int) -> range:
        """The tasks of this process's slice: all ``n``, or the ``i``-th of ``N`` near-equal runs."""
        p = parse_part(self.part)
        if p is None:
            return range(n)
        i, parts = p
        return range(i * n // parts, (i + 1) * n // parts)


def digest_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_identity(location: str | os.PathLike) -> list[Any] | None:
    """What changes when a file is replaced or edited in place: size, mtime and inode (a URL: size and ETag);
    None when it cannot be asked."""
    try:
        if storage.is_remote(location):
            from ..storage import fs as rfs

            info = rfs.info(os.fspath(location))
            return [info.get("size"), str(info.get("etag") or info.get("ETag") or "")]
        st = os.stat(location)
        return [st.st_size, st.st_mtime_ns, st.st_ino]
    except (OSError, storage.StorageError):
        return None


class Journal:
    """The finished tasks of one pass, in a folder: ``pass.json`` (what the pass reads) and ``t-<i>.json`` per
    finished task. Only files of those names (and the pass's own sub-folders) are ever removed."""

    def __init__(self, folder: str | os.PathLike, fingerprint: dict[str, Any], *, subfolders: Sequence[str] = ()):
        self.folder = Path(folder)
        self.fingerprint = fingerprint
        self.subfolders = tuple(subfolders)

    def open(self) -> "Journal":
        """Create the folder; results of another pass (other inputs or options) in it are removed first."""
        make_dir(self.folder)
        pj = self.folder / PASS_FILE
        try:
            same = json.loads(pj.read_text()) == self.fingerprint
        except (OSError, ValueError):
            same = False
        if not same:
            self.clear()
            atomic_write_json(pj, self.fingerprint)
        return self

    def path(self, i: int) -> Path:
        return self.folder / f"t-{i:06d}.json"

    def load(self, i: int) -> dict[str, Any] | None:
        try:
            rec = json.loads(self.path(i).read_text())
        except (OSError, ValueError):
            return None
        return rec if isinstance(rec, dict) else None

    def save(self, i: int, result: dict[str, Any]) -> None:
        # no fsync: a result lost with the machine's power is a task done again (an empty or cut file is no result)
        atomic_write_bytes(self.path(i), json.dumps(result, sort_keys=True).encode(), tmp_name=f".{self.path(i).name}.tmp")

    def done(self) -> set[int]:
        try:
            return {int(m.group(1)) for n in os.listdir(self.folder) if (m := _RESULT.fullmatch(n))}
        except OSError:
            return set()

    def clear(self, *, keep_fingerprint: bool = False) -> None:
        """Remove the task results and the pass's sub-folders (only files this journal names)."""
        if not self.folder.is_dir():
            return
        for n in os.listdir(self.folder):
            if _RESULT.fullmatch(n) or (n == PASS_FILE and not keep_fingerprint) or re.fullmatch(r"\..+\.tmp", n):
                (self.folder / n).unlink(missing_ok=True)
        for sub in self.subfolders:
            d = self.folder / sub
            if d.is_dir() and not d.is_symlink():
                for n in os.listdir(d):
                    p = d / n
                    if p.is_file() and not p.is_symlink():
                        p.unlink()
                try:
                    d.rmdir()
                except OSError:
                    pass

    @contextmanager
    def merging(self) -> Iterator[None]:
        """Held by the one process that turns the finished tasks into the pass's result: two ``--part`` runs that
        finish together do it one after the other (the second finds it done)."""
        with file_lock(self.folder / MERGE_LOCK):
            yield


class ResultStore(Protocol):
    """Where a pass keeps its tasks' results (a :class:`Journal`, or ``stats``' cache of per-shard partials)."""

    def done(self) -> set[int]: ...

    def load(self, i: int) -> dict[str, Any] | None: ...

    def save(self, i: int, result: dict[str, Any]) -> None: ...


def run_pass(fn: Callable[[Any, Any], dict[str, Any]], shared: Any, tasks: Sequence[Any], store: ResultStore, *,
             opts: PassOptions, weights: Sequence[int], desc: str, unit: str = "sample",
             reusable: Callable[[int, dict[str, Any]], bool] = lambda i, r: True,
             on_result: Callable[[int, dict[str, Any]], None] | None = None,
             what: str = "pass", lock: Path | None | bool = True, longest_first: bool = False) -> "PassProgress":
    """Run ``fn(shared, tasks[i])`` for the tasks of this slice that ``store`` does not hold (or holds a result of
    that ``reusable`` refuses), saving each result as it arrives. ``weights[i]``: task ``i``'s share of the
    progress bar (its samples). Two runs over overlapping slices are refused: an ``fcntl`` lock on the slice's
    range of ``<lock>/.defm-lock`` (default: the journal's folder; ``False``: none); the kernel drops it if a run
    dies. ``longest_first``: the heaviest tasks start first, so the last to finish is a short one."""
    from tqdm import tqdm

    mine = opts.task_range(len(tasks))
    folder = getattr(store, "folder", None) if lock is True else lock or None
    guard = OutputLock(folder, mine.start, mine.stop if opts.part else None, what=f"a second {what}") \
        if folder is not None else nullcontext()
    with guard:
        finished = store.done()
        todo = [i for i in mine if not (i in finished and (r := store.load(i)) is not None and reusable(i, r))]
        reused = len(mine) - len(todo)
        if longest_first:
            todo.sort(key=lambda i: -weights[i])
        todo_set = set(todo)
        bar = tqdm(total=sum(weights[i] for i in mine), initial=sum(weights[i] for i in mine if i not in todo_set),
                   unit=unit, desc=desc, disable=not opts.progress, delay=BAR_DELAY_S)

        def saved(j: int, result: dict[str, Any]) -> None:
            i = todo[j]
            store.save(i, result)
            if on_result is not None:
                on_result(i, result)
            bar.update(weights[i])

        try:
            run_jobs(fn, shared, [tasks[i] for i in todo], on_result=saved, executor=opts.executor,
                     workers=max(1, min(opts.workers, len(todo))), address=opts.ray_address,
                     describe=lambda j: f"{what} task {todo[j]}")
        finally:
            bar.close()
    return PassProgress(len(tasks), len(mine), len(todo), reused, len(store.done() & set(range(len(tasks)))))


@dataclass(frozen=True)
class PassProgress:
    """How far a pass got: its tasks, this slice's, those run now and those reused from an interrupted run, and
    how many of all tasks have a result (every part's)."""

    total: int
    in_slice: int
    run: int
    reused: int
    finished: int

    @property
    def complete(self) -> bool:
        return self.finished == self.total
