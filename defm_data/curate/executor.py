"""Where per-cluster work runs: this process and forked workers (``local``), or Ray tasks (``ray``).

Every curation step that scales with the data is a list of independent tasks, ``fn(shared, task) -> result``,
over one read-only ``shared`` object (the embedding rows and what the step needs of them). Results come back
to the caller as they finish, but the caller combines them by task number, never by arrival, so the selection
has the same bytes whatever the workers or the executor.

The embedding rows travel as :class:`VectorSource`: a memory-mapped matrix pickles as its file name, shape and
offset (a Ray worker or a spawned process maps the same file), an in-memory one as its bytes (Ray puts it in the
object store once).
"""
from __future__ import annotations

import contextlib
import mmap
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..parallel import compute_threads, run_tasks
from .kmeans import faiss_threads

EXECUTORS = ("local", "ray")


class VectorSource:
    """An (N, D) matrix that pickles as its file when it is a memory map."""

    def __init__(self, array: np.ndarray):
        self.array = array

    def __getstate__(self) -> dict[str, Any]:
        a = self.array
        if isinstance(a, np.memmap) and getattr(a, "filename", None) and isinstance(a.base, mmap.mmap):
            return {"file": a.filename, "dtype": a.dtype.str, "shape": a.shape, "offset": int(a.offset),
                    "order": "F" if (a.flags.f_contiguous and not a.flags.c_contiguous) else "C"}
        return {"array": np.asarray(a)}

    def __setstate__(self, st: dict[str, Any]) -> None:
        if "array" in st:
            self.array = st["array"]
        else:
            self.array = np.memmap(st["file"], dtype=np.dtype(st["dtype"]), mode="r", shape=tuple(st["shape"]),
                                   offset=st["offset"], order=st["order"])


def _apply(job: tuple[Callable[[Any, Any], Any], Any, Any]) -> Any:
    fn, shared, task = job
    return fn(shared, task)


def _apply_in_one_thread(fn: Callable[[Any, Any], Any], shared: Any, task: Any) -> Any:
    """A Ray task of one CPU: one thread for faiss, OpenCV and torch, as in a local worker."""
    with compute_threads(1), faiss_threads(1):
        return fn(shared, task)


def _apply_in_worker(job: tuple[Callable[[Any, Any], Any], Any, Any]) -> Any:
    with faiss_threads(1):
        return _apply(job)


@dataclass
class Runner:
    """Runs a step's tasks: ``executor`` ``local`` (``workers`` processes, this one included) or ``ray``
    (``address``, else ``RAY_ADDRESS``, else a small local Ray). Inside :meth:`session` one Ray serves every
    step and is shut down at its end when the session started it."""

    executor: str = "local"
    workers: int = 1
    address: str | None = None
    _session: int = field(default=0, repr=False, compare=False)
    _started: bool = field(default=False, repr=False, compare=False)

    @contextlib.contextmanager
    def session(self) -> Iterator["Runner"]:
        self._session += 1
        try:
            yield self
        finally:
            self._session -= 1
            if not self._session and self._started:
                import ray

                ray.shutdown()
                self._started = False

    def map(self, fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Any],
            on_result: Callable[[int, Any], None]) -> None:
        """``on_result(i, fn(shared, tasks[i]))`` for every task, here, in completion order."""
        if not tasks:
            return
        if self.executor == "ray":
            from ..convert.executors.ray import _connect, _import_ray

            ray = _import_ray()
            started = _connect(ray, self.address)
            self._started |= started
            try:
                _map_ray(ray, fn, shared, tasks, on_result)
            finally:
                if started and not self._session:
                    ray.shutdown()
                    self._started = False
        elif self.workers <= 1 or len(tasks) == 1:
            for i, t in enumerate(tasks):
                on_result(i, fn(shared, t))
        else:
            # one faiss thread per process while several processes share the cores, this one included
            with faiss_threads(1):
                run_tasks(_apply_in_worker, [(fn, shared, t) for t in tasks], processes=self.workers,
                          on_result=on_result)


def _map_ray(ray: Any, fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Any],
             on_result: Callable[[int, Any], None]) -> None:
    from ..convert.executors.ray import run_windowed

    remote = ray.remote(num_cpus=1, max_retries=0)(_apply_in_one_thread)
    fn_ref, shared_ref = ray.put(fn), ray.put(shared)  # one copy in the object store, not one per task
    run_windowed(ray, lambda i: remote.remote(fn_ref, shared_ref, tasks[i]), range(len(tasks)), on_result,
                 lambda i: f"curation task {i}")
