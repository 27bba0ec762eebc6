"""Run independent tasks on several cores, with the calling process working too.

``run_tasks(fn, tasks, processes=N, on_result=...)`` runs ``fn(task)`` for every task. The calling process and
``N - 1`` worker processes take the next unclaimed task from a shared counter, so nobody waits for a process that
is still starting: on a small job the caller simply does everything itself, and a worker that finds no task left
exits. ``on_result(i, result)`` runs in the calling process as results arrive (completion order), so callers can
report progress and commit results as they come.

Workers are forked where the platform allows it (Linux): they start in milliseconds, with the caller's imports,
which is what makes parallelism pay off on jobs of a few seconds. A freshly spawned interpreter has to import
numpy, OpenCV and torch again, which costs seconds. Elsewhere they are spawned. While tasks run, every process
uses one thread for torch, OpenCV and the BLAS libraries (one process per core is the parallelism). A worker ends
with its caller, also when the caller is killed with ``kill -9`` (Linux), so no orphan keeps writing.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import queue
import signal
import sys
import traceback
from typing import Any, Callable, Iterator, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

#: how often the caller checks, while waiting for the last results, that the workers are still alive (seconds)
_POLL_S = 0.5
#: how long a worker may take to stop after the caller failed, before it is killed (seconds)
_GRACE_S = 2.0


def usable_cpus() -> int:
    """CPUs this process may run on (the affinity mask where the platform has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def start_method() -> str:
    return "fork" if "fork" in mp.get_all_start_methods() else "spawn"


class WorkerError(RuntimeError):
    """A worker process died without reporting its task's result."""


def _claim(counter: Any, n: int) -> int | None:
    with counter.get_lock():
        i = counter.value
        if i >= n:
            return None
        counter.value = i + 1
        return i


def _one_thread_per_process() -> None:
    """In a worker: one thread for the numeric libraries, loaded already or later (one process per core is the
    parallelism). torch is configured only when it is loaded: importing it here would cost seconds of CPU."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OPENCV_FOR_THREADS_NUM"):
        os.environ[var] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    if "cv2" in sys.modules and start_method() == "spawn":  # a forked worker inherits one thread (see run_tasks)
        sys.modules["cv2"].setNumThreads(1)


@contextlib.contextmanager
def compute_threads(n: int) -> Iterator[None]:
    """OpenCV's threads and torch's intra-op threads (if torch is loaded) set to ``n`` in this process for the
    block, then restored.

    OpenCV's own pool matters even where nothing asks for threads: with two threads ``calcHist`` of a 640×480
    frame burns twice the CPU time in the same wall time, the second core that a worker process needs. Its pool is
    reconfigured only when the count changes: a process forked from one that used the pool must not reconfigure
    it (see :func:`run_tasks`)."""
    import cv2

    torch = sys.modules.get("torch")
    before = cv2.getNumThreads(), (torch.get_num_threads() if torch is not None else None)
    if before[0] != n:
        cv2.setNumThreads(n)
    if torch is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if cv2.getNumThreads() != before[0]:
            cv2.setNumThreads(before[0])
        if torch is not None:
            torch.set_num_threads(before[1])


def _die_with(parent: int) -> None:
    """In a worker: end when the caller ends, even by ``kill -9``, so no orphan keeps writing its task's files
    beside the caller's next run (Linux; elsewhere a worker stops at its next result)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the caller died before the line above
        os._exit(1)


def _worker(fn: Callable[[Any], Any], tasks: Sequence[Any], counter: Any, results: Any, parent: int) -> None:
    _die_with(parent)
    _one_thread_per_process()
    while (i := _claim(counter, len(tasks))) is not None:
        try:
            results.put((i, True, fn(tasks[i])))
        except BaseException as e:  # reported to the caller, which raises it
            try:
                pickle.dumps(e)
                err: BaseException = e
            except Exception:
                err = RuntimeError(f"task {i} failed in a worker:\n{traceback.format_exc()}")
            results.put((i, False, err))
            return


def run_tasks(fn: Callable[[T], R], tasks: Sequence[T], *, processes: int,
              on_result: Callable[[int, R], None]) -> None:
    """``fn(task)`` for every task, here and in ``processes - 1`` workers; ``on_result(i, result)`` here.

    ``fn`` must be a module-level function and tasks and results picklable. A worker's exception is raised here;
    so is :class:`WorkerError` when a worker dies without a word (killed, out of memory).
    """
    n = len(tasks)
    processes = max(1, min(processes, n))
    if processes == 1:
        for i, t in enumerate(tasks):
            on_result(i, fn(t))
        return
    ctx = mp.get_context(start_method())
    counter = ctx.Value("l", 0)
    results = ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(fn, tasks, counter, results, os.getpid()), daemon=True)
               for _ in range(processes - 1)]
    done: set[int] = set()
    finished = False

    def take(block: bool) -> bool:
        try:
            i, ok, value = results.get(timeout=_POLL_S) if block else results.get_nowait()
        except queue.Empty:
            return False
        if not ok:
            raise value
        done.add(i)
        on_result(i, value)
        return True

    # this process is one of the workers now. Set before they fork, so that they inherit one thread: a forked child
    # must not reconfigure OpenCV's thread pool, whose threads stayed behind in this process (it can wait forever)
    with compute_threads(1):
        for w in workers:
            w.start()
        try:
            while (i := _claim(counter, n)) is not None:
                on_result(i, fn(tasks[i]))
                done.add(i)
                while take(block=False):
                    pass
            # every task is claimed; wait for the workers' last ones
            while len(done) < n:
                if not take(block=True) and len(done) < n and not any(w.is_alive() for w in workers):
                    while take(block=False):  # results sent just before the last worker exited
                        pass
                    if len(done) < n:
                        codes = sorted({w.exitcode for w in workers})
                        raise WorkerError(f"a worker process died (exit codes {codes}) before finishing its task")
            finished = True
        finally:
            with counter.get_lock():
                counter.value = n  # on an error: no task starts any more
            for w in workers:
                # after an error (Ctrl-C reaches every worker too) a worker gets a moment to clean up its task's files
                w.join(timeout=0 if finished else _GRACE_S)
                if w.is_alive():
                    w.kill()
                w.join()
            results.close()
