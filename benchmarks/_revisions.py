"""Measuring the ``defm_data`` package of another git revision beside the working tree's: the package unpacked from
git, and a fresh child process that imports the package it is given (and no other) and prints its figures as JSON.
Shared by the benchmarks with ``--before REV``."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path
from typing import Sequence

REPO = Path(__file__).resolve().parents[1]


def export_revision(rev: str, dest: Path) -> Path:
    """The ``defm_data`` package of git revision ``rev``, unpacked under ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    tar = dest / "rev.tar"
    subprocess.run(["git", "-C", str(REPO), "archive", "--format=tar", "-o", str(tar), rev, "defm_data"], check=True)
    with tarfile.open(tar) as tf:
        tf.extractall(dest, filter="data")
    return dest


def run_child(code: str, args: Sequence[str], pythonpath: Path, *, cwd: Path, timeout: float | None = None,
              unfinished: str = "finished") -> dict:
    """``python -c code *args`` with ``pythonpath`` first on its path, one OpenMP thread, in ``cwd``: the last line
    of its output that starts with ``{``, as JSON. A failure gives ``{"error": the last line of its stderr,
    "stderr": its end}``, a timeout ``{"error": "not <unfinished> after <timeout> s"}``.

    ``cwd`` may not be the repository or inside it: ``-c`` puts the working directory first on ``sys.path``, so the
    child would import the working tree's package whatever ``pythonpath`` says."""
    where = Path(cwd).resolve()
    if where == REPO or REPO in where.parents:
        raise ValueError(f"{cwd}: a child run in the repository imports its package, not {pythonpath}'s")
    env = dict(os.environ, PYTHONPATH=str(pythonpath), OMP_NUM_THREADS="1")
    try:
        r = subprocess.run([sys.executable, "-c", code, *map(str, args)], env=env, capture_output=True, text=True,
                           timeout=timeout, cwd=str(where))
    except subprocess.TimeoutExpired:
        return {"error": f"not {unfinished} after {timeout:.0f} s"}
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode or not lines:
        tail = r.stderr.strip().splitlines()
        return {"error": tail[-1] if tail else f"exit {r.returncode}", "stderr": r.stderr[-2000:]}
    return json.loads(lines[-1])
