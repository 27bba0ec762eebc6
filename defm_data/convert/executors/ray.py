"""``--executor ray``: the engine's work units as Ray tasks.

Each task runs :func:`defm_data.convert.units.run_unit` — the very function the local executor runs, with one
OpenCV thread as in a local worker — so it writes the unit's shards, index rows and record (the commit marker)
straight into ``--out``; the driver only collects the records as tasks finish and hands them to the engine's
``on_done``. Units are deterministic, so a Ray conversion gives the same shard bytes as a local one, and an
interrupted one resumes like any other (finished units have their records on disk). :func:`run_windowed` is the
task loop itself, and :func:`run_ray_tasks` the whole of it (start or reach Ray, ship the shared objects once, run
a function over tasks): the units run through it, and so do the other passes whose tasks commit their own files
the same way (``defm-data embed``; ``verify``, ``shard`` and ``stats`` through
:func:`defm_data.convert.executors.run_jobs`).

Where Ray runs:

* ``address`` (``--ray-address``) or ``RAY_ADDRESS``: connect to that cluster. Every node must have defm-data
  installed and see the input and ``--out`` at the same paths (a shared file system); the driver checks each
  finished unit's shards on its own view of ``--out`` and stops with a clear error if they are not there.
* neither: start a small local Ray (2 CPUs, no dashboard) for this conversion and shut it down afterwards.
  A Ray already initialised by the caller is used as is and left running.
"""
from __future__ import annotations

import os
from collections import deque
from pathlib import Path
from dataclasses import dataclass
from typing import Any, Callable, Sequence, TypeVar

from ...parallel import compute_threads
from ..converter import ConversionError
from ..plan import ConvertSpec, Plan
from ..units import run_unit
from . import OnDone

T = TypeVar("T")

LOCAL_NUM_CPUS = 2
#: tasks kept in flight per cluster CPU: enough to hide scheduling gaps, few enough to keep the driver light
IN_FLIGHT_PER_CPU = 2


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ConversionError("--executor ray needs Ray: pip install 'defm-data[ray]'") from None
    return ray


def _connect(ray, address: str | None) -> bool:
    """Initialise Ray if needed; True when this call started it (and so must shut it down)."""
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    try:
        if address:
            ray.init(address=address, logging_level="WARNING", log_to_driver=False)
        else:
            ray.init(num_cpus=LOCAL_NUM_CPUS, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise ConversionError(f"--executor ray: could not start or reach {where}: {e}") from None
    return True


def _in_one_thread(fn: Callable[[Any, Any], Any], shared: Any, task: Any) -> Any:
    """``fn(shared, task)`` in a Ray task of one CPU: OpenCV's pool of threads would burn the CPU of the tasks
    beside it (``calcHist`` takes twice the CPU time in the same wall time with two threads)."""
    with compute_threads(1):
        return fn(shared, task)


def _run_unit_job(spec: ConvertSpec, job: tuple[int, list[str], dict[str, int]]) -> dict[str, Any]:
    return run_unit(spec, *job)


def _check_visible(out: Path, rec: dict[str, Any]) -> None:
    for s in rec["shards"]:
        p = out / s["path"]
        if not p.exists() or p.stat().st_size != s["bytes"]:
            raise ConversionError(
                f"--executor ray: unit {rec['unit']} reports shard {s['path']} ({s['bytes']} bytes) but the driver "
                f"does not see it in {out}; the Ray workers must write to a file system the driver shares")


@dataclass
class RayExecutor:
    address: str | None = None

    def __call__(self, spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone) -> None:
        run_units_ray(spec, plan, todo, on_done, address=self.address)


def run_windowed(ray: Any, submit: Callable[[T], Any], items: Sequence[T], on_done: Callable[[T, Any], None],
                 what: Callable[[T], str]) -> None:
    """``submit(item)`` (a Ray task) for every item, ``IN_FLIGHT_PER_CPU`` per cluster CPU in flight;
    ``on_done(item, result)`` here, in completion order. An error or Ctrl-C cancels the tasks still running."""
    cpus = int(ray.cluster_resources().get("CPU", 1)) or 1
    window = max(2, IN_FLIGHT_PER_CPU * cpus)
    queue = deque(items)
    running: dict[Any, T] = {}
    try:
        while queue or running:
            while queue and len(running) < window:
                item = queue.popleft()
                running[submit(item)] = item
            ready, _ = ray.wait(list(running), num_returns=1)
            for ref in ready:
                item = running.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as e:
                    raise ConversionError(f"--executor ray: {what(item)} failed: {e}") from e
                on_done(item, result)
    finally:
        for ref in running:  # do not leave orphan tasks writing
            ray.cancel(ref, force=True)


def run_units_ray(spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone, address: str | None = None) -> None:
    """Run the units ``todo`` of ``plan`` as Ray tasks; ``on_done(record)`` for each, in completion order."""
    out = Path(spec.out)

    def finished(i: int, rec: dict[str, Any]) -> None:
        _check_visible(out, rec)
        on_done(rec)

    run_ray_tasks(_in_one_thread, _UnitJobs(plan, todo), finished, shared=(_run_unit_job, spec), address=address,
                  what=lambda i: f"unit {todo[i]}")


@dataclass
class _UnitJobs(Sequence):
    """Each unit's task, its inputs cut from the plan as it is submitted (not every unit's at once)."""

    plan: Plan
    todo: list[int]

    def __len__(self) -> int:
        return len(self.todo)

    def __getitem__(self, i):  # type: ignore[override]
        u = self.todo[i]
        return ((u, self.plan.unit_items(u), self.plan.unit_offsets(u)),)


def run_ray_tasks(fn: Callable[..., Any], tasks: Sequence[tuple[Any, ...]], on_result: Callable[[int, Any], None], *,
                  shared: tuple[Any, ...] = (), address: str | None = None,
                  what: Callable[[int], str] = lambda i: f"task {i}", num_gpus: float = 0) -> None:
    """``fn(*shared, *tasks[i])`` for every task, as Ray tasks of one CPU (and ``num_gpus``: Ray shows a task only
    the GPUs it asked for) on ``address``, ``RAY_ADDRESS`` or a local Ray (see the module docstring);
    ``on_result(i, result)`` in the driver, in completion order (:func:`run_windowed`).

    ``shared`` goes into the object store once, not once per task; ``fn`` and the results must pickle. A task that
    fails stops the run with a :class:`ConversionError` naming it (``what(i)``).
    """
    if not tasks:
        return
    ray = _import_ray()
    started = _connect(ray, address)
    try:
        task = ray.remote(num_cpus=1, num_gpus=num_gpus, max_retries=0)(fn)
        refs = [ray.put(obj) for obj in shared]  # one copy in the object store, not one per task
        run_windowed(ray, lambda i: task.remote(*refs, *tasks[i]), range(len(tasks)), on_result, what)
    finally:
        if started:
            ray.shutdown()
