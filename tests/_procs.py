"""Start a CLI run and kill it with SIGKILL once it has got far enough: the crash-and-resume tests."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import Callable

import pytest

CLI = [sys.executable, "-m", "defm_data.cli"]


def kill_when(args: list[str], ready: Callable[[], bool], *, group: bool = False, timeout: float = 60.0) -> None:
    """Run ``defm-data args``; SIGKILL it as soon as ``ready()`` holds (the whole process group with ``group``:
    the driver and its workers). A run that finishes first fails the test: it must be made longer."""
    proc = subprocess.Popen(CLI + args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=group)
    deadline = time.time() + timeout
    while not ready() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    if proc.poll() is not None:
        pytest.fail("the run finished before it could be killed; make it longer")
    (os.killpg if group else os.kill)(proc.pid, signal.SIGKILL)
    proc.wait()
