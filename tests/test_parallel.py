"""run_tasks: every task once, results to the caller, the caller working too, failures surfaced."""
from __future__ import annotations

import os
import time

import pytest

from defm_data.parallel import WorkerError, run_tasks


def _square(x: int) -> tuple[int, int]:
    time.sleep(0.02)
    return x * x, os.getpid()


def _fail_on(x: int) -> int:
    if x == 3:
        raise ValueError(f"bad task {x}")
    time.sleep(0.05)
    return x


def _die_in_workers(task: tuple[int, int]) -> int:
    x, caller = task
    if os.getpid() != caller:
        os._exit(3)  # a worker killed mid-task: nothing reported
    time.sleep(0.2)
    return x


def test_every_task_once_in_several_processes():
    got: dict[int, tuple[int, int]] = {}
    run_tasks(_square, list(range(40)), processes=3, on_result=lambda i, r: got.setdefault(i, r))
    assert sorted(got) == list(range(40)) and all(got[i][0] == i * i for i in got)
    pids = {pid for _, pid in got.values()}
    assert os.getpid() in pids and len(pids) >= 2  # the caller worked, and so did a worker


def test_one_process_runs_here_in_order():
    order = []
    run_tasks(_square, [3, 1, 2], processes=1, on_result=lambda i, r: order.append((i, r[0], r[1])))
    assert order == [(0, 9, os.getpid()), (1, 1, os.getpid()), (2, 4, os.getpid())]


def test_a_task_error_is_raised_in_the_caller():
    with pytest.raises(ValueError, match="bad task 3"):
        run_tasks(_fail_on, list(range(8)), processes=2, on_result=lambda i, r: None)


def test_a_dead_worker_is_reported():
    with pytest.raises(WorkerError, match="died"):
        run_tasks(_die_in_workers, [(i, os.getpid()) for i in range(6)], processes=2, on_result=lambda i, r: None)
