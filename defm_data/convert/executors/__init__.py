"""Executors run work where the user asks: this process, local worker processes, or Ray tasks (``--executor``).

Two entry points share the two pools (:func:`defm_data.parallel.run_tasks` for local processes,
:func:`.ray.run_ray_tasks` for Ray):

* a conversion's executor is a callable ``run(spec, plan, todo, on_done)``: it runs
  :func:`defm_data.convert.units.run_unit` for each unit in ``todo`` and calls ``on_done(record)`` in the driver
  as each unit commits. Units are deterministic and commit themselves, so every executor gives the same bytes and
  resumes the same way;
* :func:`run_jobs` runs any module-level ``fn(shared, task)`` over a list of tasks on either pool: the whole-set
  passes (``verify``, ``shard``, ``stats``) go through it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol, Sequence

from ...parallel import run_tasks
from ..converter import ConversionError
from ..plan import ConvertSpec, Plan

OnDone = Callable[[dict[str, Any]], None]
EXECUTORS = ("local", "ray")


class Executor(Protocol):
    def __call__(self, spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone) -> None: ...


def check_executor(name: str) -> None:
    if name not in EXECUTORS:
        raise ConversionError(f"unknown executor {name!r}; expected {' or '.join(EXECUTORS)}")


def get_executor(name: str, *, workers: int = 1, address: str | None = None) -> Executor:
    """The executor called ``name``: ``local`` (``workers`` processes) or ``ray`` (``address`` or a local Ray)."""
    check_executor(name)
    if name == "local":
        from .local import LocalExecutor

        return LocalExecutor(workers)
    from .ray import RayExecutor

    return RayExecutor(address)


@dataclass
class _Bound(Sequence):
    """``(fn, shared, task)`` for each task, made when a process claims it."""

    fn: Callable[[Any, Any], Any]
    shared: Any
    tasks: Sequence[Any]

    def __len__(self) -> int:
        return len(self.tasks)

    def __getitem__(self, i):  # type: ignore[override]
        return self.fn, self.shared, self.tasks[i]


def _call(job: tuple[Callable[[Any, Any], Any], Any, Any]) -> Any:
    fn, shared, task = job
    return fn(shared, task)


def run_jobs(fn: Callable[[Any, Any], Any], shared: Any, tasks: Sequence[Any], *, on_result: Callable[[int, Any], None],
             executor: str = "local", workers: int = 1, address: str | None = None,
             describe: Callable[[int], str] = lambda i: f"task {i}") -> None:
    """``fn(shared, task)`` for every task, on ``executor``: ``local`` (this process and ``workers - 1`` forked
    workers) or ``ray`` (one CPU a task, at ``address``, ``RAY_ADDRESS`` or a local Ray). ``on_result(i, result)``
    runs here, in completion order. ``fn`` must be a module-level function; ``shared`` and results picklable."""
    check_executor(executor)
    if executor == "local":
        run_tasks(_call, _Bound(fn, shared, tasks), processes=workers, on_result=on_result)
        return
    from .ray import _in_one_thread, run_ray_tasks

    run_ray_tasks(_in_one_thread, _Single(tasks), on_result, shared=(fn, shared), address=address, what=describe)


@dataclass
class _Single(Sequence):
    """Each task as the one argument after the shared ones (:func:`.ray.run_ray_tasks` spreads a task's tuple)."""

    tasks: Sequence[Any]

    def __len__(self) -> int:
        return len(self.tasks)

    def __getitem__(self, i):  # type: ignore[override]
        return (self.tasks[i],)
