"""Keep freed memory in the process, so that a large buffer freed and allocated again costs no page faults.

glibc's malloc, as configured by default, serves a buffer of a few MiB from the heap once one such buffer has been
freed, but hands the top of the heap back to the OS as soon as more than twice that lies free there. A job that
allocates a batch of large tensors (24 log1p3 outputs of 3.5 MiB, say), frees them and allocates the next batch
then gets every page of every buffer from the OS again, zeroed and faulted in one page at a time: about 1 ms for a
640×480 log1p3 output on a 2-core VM, as much as the transform's own arithmetic. PyTorch's CPU tuning guide
recommends jemalloc or tcmalloc for the same reason.

:func:`keep_freed_memory` tells glibc to serve buffers below :data:`MMAP_THRESHOLD` from the heap and to keep up to
:data:`TRIM_THRESHOLD` of freed memory there: a process's resident size then stays near its peak instead of
shrinking after it. Every ``defm-data`` command calls it, and so does every worker of a
:class:`~defm_data.stream.StreamLoader`. A process of your own can call it too. It changes nothing where the
C library is not glibc, where the environment already tunes malloc (``MALLOC_*_``, ``GLIBC_TUNABLES`` with
``glibc.malloc``), or where ``DEFM_KEEP_FREED_MEMORY=0``.
"""
from __future__ import annotations

import ctypes
import os
import sys

#: buffers below this come from the heap, never from a mapping of their own (glibc's ceiling for its dynamic one)
MMAP_THRESHOLD = 32 << 20
#: freed memory the heap keeps at its top before handing any back to the OS
TRIM_THRESHOLD = 256 << 20
#: set to 0 to leave malloc as the C library configures it
OPT_OUT = "DEFM_KEEP_FREED_MEMORY"

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt's parameter numbers (malloc.h)
_TUNING_VARIABLES = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")

_applied: bool | None = None  # this process's answer, once asked (a forked child inherits it with the settings)


def keep_freed_memory() -> bool:
    """Configure glibc's malloc as the module docstring says; whether this process's malloc is now so configured.

    Safe to call any number of times, from any process: only the first call in a process does anything.
    """
    global _applied
    if _applied is None:
        _applied = _configure()
    return _applied


def _configure() -> bool:
    if os.environ.get(OPT_OUT, "").strip() == "0" or not sys.platform.startswith("linux"):
        return False
    if any(v in os.environ for v in _TUNING_VARIABLES) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        return False  # the user's own settings win
    try:
        libc = ctypes.CDLL(None)  # the C library this process already runs on
        libc.gnu_get_libc_version  # only glibc has it: musl's malloc takes no such settings
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # mallopt returns 1 on success; setting either threshold also stops glibc from moving them itself
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
