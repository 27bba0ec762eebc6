"""``--executor local``: units in this process, or in ``--workers N`` spawned processes.

A worker that receives Ctrl-C (SIGINT goes to the whole process group) exits at once and quietly: its unit has no
record yet, so the next run redoes it; the driver reports the interruption once. When the driver stops for any
reason, queued units are cancelled and the workers it started are ended, so nothing keeps writing into ``--out``.
"""
from __future__ import annotations

import os
import signal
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
        pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context("spawn"),
                                   initializer=_quiet_interrupt)
        try:
            pending = {pool.submit(run_unit, spec, u, plan.unit_items(u), plan.unit_offsets(u)) for u in todo}
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    on_done(f.result())
        except BaseException:
            _stop(pool)
            raise
        pool.shutdown(wait=True)


def _quiet_interrupt() -> None:
    """In a worker: Ctrl-C ends the process without a traceback (the driver says what happened)."""
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))


def _stop(pool: ProcessPoolExecutor) -> None:
    """Cancel queued units and end the workers this pool started (a unit without its record is redone later)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # the pool's own children, taken before
    pool.shutdown(wait=False, cancel_futures=True)                    # shutdown forgets them
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=5)
