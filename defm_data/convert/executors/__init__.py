"""Executors run a plan's unfinished work units; the engine picks one by name (``--executor``).

An executor is a callable ``run(spec, plan, todo, on_done)``: it runs :func:`defm_data.convert.units.run_unit`
for each unit in ``todo`` (wherever it likes: this process, local worker processes, Ray tasks) and calls
``on_done(record)`` in the driver as each unit commits. Units are deterministic and commit themselves, so every
executor gives the same bytes and resumes the same way.
"""
from __future__ import annotations

from typing import Any, Callable, Protocol

from ..converter import ConversionError
from ..plan import ConvertSpec, Plan

OnDone = Callable[[dict[str, Any]], None]


class Executor(Protocol):
    def __call__(self, spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone) -> None: ...


def get_executor(name: str, *, workers: int = 1, address: str | None = None) -> Executor:
    """The executor called ``name``: ``local`` (``workers`` processes) or ``ray`` (``address`` or a local Ray)."""
    if name == "local":
        from .local import LocalExecutor

        return LocalExecutor(workers)
    if name == "ray":
        from .ray import RayExecutor

        return RayExecutor(address)
    raise ConversionError(f"unknown executor {name!r}; expected local or ray")
