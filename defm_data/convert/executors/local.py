"""``--executor local``: units in this process, or in ``--workers N`` spawned processes."""
from __future__ import annotations

from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context

from ..plan import ConvertSpec, Plan
from ..units import run_unit
from . import OnDone


@dataclass
class LocalExecutor:
    workers: int = 1

    def __call__(self, spec: ConvertSpec, plan: Plan, todo: list[int], on_done: OnDone) -> None:
        if self.workers <= 1 or len(todo) <= 1:
            for u in todo:
                on_done(run_unit(spec, u, plan.unit_items(u), plan.unit_offsets(u)))
            return
        # spawn: workers start clean (no forked locks or torch threads) and import only what a unit needs
        with ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn")) as pool:
            pending = {pool.submit(run_unit, spec, u, plan.unit_items(u), plan.unit_offsets(u)) for u in todo}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    on_done(f.result())
