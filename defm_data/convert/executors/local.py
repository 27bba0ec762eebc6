"""``--executor local``: units in this process, or with ``--workers N`` in this process and N − 1 workers.

With several workers the plan's units are cut into fragments (:func:`defm_data.convert.plan.plan_tasks`), so the
work spreads evenly even over a set of one and a bit units; this process and the workers take tasks in turn
(:func:`defm_data.parallel.run_tasks`), and this process assembles each unit as its last fragment comes in
(:mod:`defm_data.convert.fragments`). The shards are the bytes a single process writes.

When the driver stops for any reason (Ctrl-C reaches the whole process group), the workers are ended and no
further task starts, so nothing keeps writing into ``--out``; a unit without its record is redone by the next run.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ...parallel import run_tasks
from ..converter import Converter, get_converter
from ..fragments import assemble_unit, run_fragment
from ..plan import ConvertSpec, FragmentTask, Plan, UnitTask, plan_tasks
from ..units import FRAGMENTS_DIR, UNITS_DIR, remove_fragments, run_unit
from . import OnDone


def _run(job: tuple[ConvertSpec, UnitTask | FragmentTask, list[str], dict[str, int]]) -> dict[str, Any]:
    spec, task, items, offsets = job
    if isinstance(task, UnitTask):
        return run_unit(spec, task.unit, items, offsets)
    return run_fragment(spec, task, items)


@dataclass
class _Jobs(Sequence):
    """Each task's job, made when a process claims it: its inputs are cut from the plan then, not all at once."""

    spec: ConvertSpec
    plan: Plan
    tasks: list[UnitTask | FragmentTask]

    def __len__(self) -> int:
        return len(self.tasks)

    def __getitem__(self, i):  # type: ignore[override]
        t = self.tasks[i]
        items = self.plan.unit_items(t.unit)
        if isinstance(t, FragmentTask):
            items = items[t.start:t.stop]
        return self.spec, t, items, self.plan.unit_offsets(t.unit)


@dataclass
class LocalExecutor:
    workers: int = 1

    def __call__(self, spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone) -> None:
        if self.workers <= 1 or not todo:
            for u in todo:
                on_done(run_unit(spec, u, plan.unit_items(u), plan.unit_offsets(u)))
            return
        # a converter that reads across a unit's inputs (batched inference) must see the whole unit
        splittable = get_converter(spec.source).read_unit is Converter.read_unit
        tasks = plan_tasks(plan, todo, self.workers, splittable=splittable)
        for t in tasks:
            if isinstance(t, FragmentTask) and t.index == 0:
                remove_fragments(Path(spec.out), t.unit)  # from an interrupted attempt
        jobs = _Jobs(spec, plan, tasks)
        pending: dict[int, dict[int, dict[str, Any]]] = {}

        def on_result(i: int, result: dict[str, Any]) -> None:
            task = tasks[i]
            if isinstance(task, UnitTask):
                on_done(result)
                return
            got = pending.setdefault(task.unit, {})
            got[task.index] = result
            if len(got) == task.count:
                del pending[task.unit]
                on_done(assemble_unit(spec, task.unit, plan.unit_size(task.unit), plan.unit_offsets(task.unit),
                                      [got[f] for f in range(task.count)]))

        run_tasks(_run, jobs, processes=self.workers, on_result=on_result)
        with contextlib.suppress(OSError):  # still in use by another --part, or never made
            (Path(spec.out) / UNITS_DIR / FRAGMENTS_DIR).rmdir()
