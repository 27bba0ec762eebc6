"""keep_freed_memory: freed large buffers come back without page faults, in every command and loader worker."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from defm_data import malloc

GLIBC = platform.libc_ver()[0] == "glibc"
#: whether this test process's environment leaves malloc to keep_freed_memory
UNTUNED = not any(k.startswith("MALLOC_") for k in os.environ) and "glibc.malloc" not in os.environ.get(
    "GLIBC_TUNABLES", "") and os.environ.get(malloc.OPT_OUT) != "0"

#: rounds of a batch of log1p3-sized buffers (3.5 MiB each) written and freed, as a loop over batches does
_BATCHES = """
import json, resource, sys
import numpy as np
from defm_data import malloc
applied = malloc.keep_freed_memory() if sys.argv[1] == "keep" else False
faults = []
for r in range(4):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    batch = [np.ones((3, 480, 640), np.float32) for _ in range(24)]
    del batch
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps({"applied": applied, "faults": faults}))
"""


def _batches(mode: str, **env: str) -> dict:
    environ = {k: v for k, v in os.environ.items()
               if not k.startswith("MALLOC_") and k not in (malloc.OPT_OUT, "GLIBC_TUNABLES")}
    out = subprocess.run([sys.executable, "-c", _BATCHES, mode], env={**environ, **env}, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_freed_buffers_come_back_without_page_faults():
    pages = 24 * 3 * 480 * 640 * 4 // os.sysconf("SC_PAGE_SIZE")  # of one batch
    default, kept = _batches("default"), _batches("keep")
    assert kept["applied"] is True
    # glibc as configured by default hands the freed batch back to the OS: every later batch faults in again
    assert min(default["faults"][1:]) > pages // 2
    # kept: only the first batch faults in; the later ones reuse its pages
    assert kept["faults"][0] > pages // 2
    assert max(kept["faults"][1:]) < pages // 50


@pytest.mark.parametrize("env", [{malloc.OPT_OUT: "0"}, {"MALLOC_TRIM_THRESHOLD_": "1000000"},
                                 {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1000000"}])
def test_the_users_own_malloc_settings_win(env):
    """Opted out, or malloc tuned by the environment: nothing is changed (and the batches fault as before)."""
    got = _batches("keep", **env)
    assert got["applied"] is False


def test_every_command_keeps_freed_memory(monkeypatch, tmp_path):
    from defm_data import cli

    calls = []
    monkeypatch.setattr(cli, "keep_freed_memory", lambda: calls.append(1) or True)
    r = CliRunner().invoke(cli.app, ["inspect", str(tmp_path / "missing")])
    assert calls == [1], r.output


def test_loader_workers_keep_freed_memory_then_run_the_callers_init(tmp_path, monkeypatch):
    """In each worker, malloc is configured before the caller's own worker_init_fn runs."""
    monkeypatch.setattr(malloc, "_applied", None)  # as in a process that never called it: workers inherit that
    from _setmaker import make_set
    from defm_data.stream import MixtureStream

    make_set(tmp_path / "s", "s", [8])
    st = MixtureStream({"seed": 0, "epoch_samples": 8, "sources": [{"name": "s", "path": str(tmp_path / "s"), "weight": 1.0}]},
                       index_cache=tmp_path / "ix")
    seen = tmp_path / "seen"
    seen.mkdir()
    loader = st.loader(batch_size=2, num_workers=2, collate_fn=lambda b: len(b),
                       worker_init_fn=_RecordApplied(seen))
    assert sum(loader) == 8
    records = sorted(p.read_text() for p in seen.iterdir())
    assert records == [str(GLIBC and UNTUNED)] * 2


class _RecordApplied:
    def __init__(self, folder: Path) -> None:
        self.folder = folder

    def __call__(self, worker_id: int) -> None:
        (self.folder / str(worker_id)).write_text(str(malloc._applied))
