"""run_tasks: every task once, results to the caller, the caller working too, failures surfaced."""
from __future__ import annotations

import os
import time

import pytest

from defm_data.parallel import WorkerError, compute_threads, run_tasks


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


def _threads_here(x: int) -> tuple[int, int, int]:
    import cv2
    import numpy as np
    import torch

    cv2.resize(np.zeros((480, 640), np.float32), (320, 240))  # OpenCV's parallel path, here in one thread
    time.sleep(0.05)
    return os.getpid(), cv2.getNumThreads(), torch.get_num_threads()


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


_CALLER = """
import os, sys, time
from defm_data.parallel import run_tasks

def task(x):
    open(os.path.join(sys.argv[1], f"{os.getpid()}.pid"), "w").close()
    time.sleep(60)
    return x

if __name__ == "__main__":
    run_tasks(task, list(range(3)), processes=3, on_result=lambda i, r: None)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs Linux /proc")
def test_workers_end_when_the_caller_is_killed(tmp_path):
    import signal
    import subprocess
    import sys

    script = tmp_path / "caller.py"
    script.write_text(_CALLER)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    deadline = time.time() + 60
    while len(list(tmp_path.glob("*.pid"))) < 3 and time.time() < deadline:
        time.sleep(0.05)
    workers = [int(p.stem) for p in tmp_path.glob("*.pid") if int(p.stem) != proc.pid]
    assert len(workers) == 2
    os.kill(proc.pid, signal.SIGKILL)  # the caller alone, not its process group
    proc.wait()
    deadline = time.time() + 10
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(_alive(w) for w in workers)


def test_every_process_computes_with_one_thread_and_the_caller_gets_its_own_back():
    """Also after this process used OpenCV's thread pool: a forked worker that reconfigured the pool it inherited
    (without its threads) waited forever, and the caller did all the work alone."""
    import cv2
    import numpy as np
    import torch

    cv2.setNumThreads(2)
    torch.set_num_threads(2)
    try:
        cv2.resize(np.zeros((480, 640), np.float32), (320, 240))  # the pool's threads now exist, in this process
        got: list[tuple[int, int, int]] = []
        run_tasks(_threads_here, list(range(12)), processes=2, on_result=lambda i, r: got.append(r))
        assert {pid for pid, _, _ in got} - {os.getpid()}  # a worker ran some
        assert {(cv, th) for _, cv, th in got} == {(1, 1)}  # OpenCV's pool too: its idle threads cost CPU time
        assert (cv2.getNumThreads(), torch.get_num_threads()) == (2, 2)
        with compute_threads(1):
            assert (cv2.getNumThreads(), torch.get_num_threads()) == (1, 1)
        assert (cv2.getNumThreads(), torch.get_num_threads()) == (2, 2)
    finally:
        cv2.setNumThreads(-1)
        torch.set_num_threads(os.cpu_count() or 1)
