"""``MixtureStream`` start-up against the epoch's length: time to the first sample and peak RSS.

Each figure comes from a fresh process: construct the stream over a small set with ``epoch_samples`` = E,
take one sample, report the seconds from construction to that sample and the process's peak RSS above what it
held before construction. ``--before REV`` runs the same measurement with the ``defm_data`` package of a git
revision beside the working tree's (side by side, one run). Every process runs under an address-space limit
(``--limit-gb``), so an epoch that does not fit fails with MemoryError instead of swapping the machine.

Run: ``python benchmarks/bench_stream_startup.py [--before REV] [--epochs 1e6,1e7,5e7,2e8,1e9]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _revisions import REPO, export_revision, run_child  # noqa: E402

_CHILD = r"""
import json, resource, sys, time
limit = int(sys.argv[3])
if limit:
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
import torch
torch.set_num_threads(1)
from defm_data.stream import MixtureStream

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) * 1024
    return 0

mixture = {"epoch_samples": int(sys.argv[2]), "sources": [{"name": "s", "path": sys.argv[1], "weight": 1}]}
MixtureStream(dict(mixture, epoch_samples=64), index_cache=False)  # warm imports and the page cache
base = status("VmRSS:")
t0 = time.perf_counter()
try:
    stream = MixtureStream(mixture, index_cache=False)
    first = next(iter(stream))
    out = {"seconds": time.perf_counter() - t0, "peak_rss": status("VmHWM:") - base, "key": first["key"]}
except MemoryError:
    out = {"error": "MemoryError", "seconds": time.perf_counter() - t0}
print(json.dumps(out))
"""


def make_set(root: Path) -> Path:
    sys.path.insert(0, str(REPO))
    from defm_data.convert.engine import ConvertSpec, convert

    out = root / "set"
    convert(ConvertSpec(source="synthetic", root=None, out=str(out),
                        options={"count": 200, "seed": 0, "width": 64, "height": 48}), progress=False)
    return out


def measure(pythonpath: Path, set_dir: Path, epoch: int, limit: int) -> dict:
    m = run_child(_CHILD, [set_dir, epoch, limit], pythonpath, cwd=set_dir.parent)
    return {"error": m["error"][:60]} if "stderr" in m else m  # (a MemoryError is the child's own figure)


def fmt(m: dict) -> str:
    if "error" in m:
        return f"{m['error']:>24s}"
    return f"{m['seconds']:9.3f} s {m['peak_rss'] / 2**20:9.1f} MiB"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", default=None, help="git revision to compare with (its defm_data package)")
    ap.add_argument("--epochs", default="1e6,1e7,5e7,2e8,1e9")
    ap.add_argument("--limit-gb", type=float, default=8.0, help="address-space limit of every measured process")
    args = ap.parse_args()
    epochs = [int(float(e)) for e in args.epochs.split(",")]
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp:
        root = Path(tmp)
        set_dir = make_set(root)
        before = export_revision(args.before, root / "before") if args.before else None
        limit = int(args.limit_gb * 2**30)
        print("MixtureStream start-up: seconds to the first sample, peak RSS above the process before construction")
        print(f"{'epoch_samples':>14s}  {'this tree':>24s}" + (f"  {args.before[:12]:>24s}" if before else ""))
        for e in epochs:
            row = f"{e:>14.0e}  {fmt(measure(REPO, set_dir, e, limit))}"
            if before:
                row += f"  {fmt(measure(before, set_dir, e, limit))}"
            print(row, flush=True)


if __name__ == "__main__":
    main()
