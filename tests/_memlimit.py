"""Run a snippet in a fresh Python process whose address space can be capped at its own peak + headroom.

The snippet gets ``status(field)`` (a ``/proc/self/status`` value in bytes) and ``limit_address_space(headroom)``
(``RLIMIT_AS`` = the peak so far + ``headroom`` bytes), and prints one JSON line as its result. Memory bounds are
checked this way, never with a timer: an allocation that grows with the input fails with MemoryError.
"""
from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

PREAMBLE = r'''
import json, resource, sys
import torch
torch.set_num_threads(1)

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) * 1024

def limit_address_space(headroom):
    limit = status("VmPeak:") + headroom
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
'''


def run_child(body: str, *args: Any, timeout: int = 300) -> dict:
    """The JSON line ``body`` printed last; fails the test with the child's stderr if it did not exit 0."""
    r = subprocess.run([sys.executable, "-c", PREAMBLE + body, *map(str, args)], capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])
