"""Opening a mixture of many sources: seconds to construct ``MixtureStream``, to its first sample, to its first 1000.

``N`` sources, each its own small set (copies of one 2-sample set, so each has its own index to build), listed in
one mixture YAML. Every figure comes from a fresh process (given up after ``--timeout`` seconds): ``cold`` with an
empty stream-index cache (each source's index is built and written: at open, or, beyond ``EAGER_INDEX_SOURCES``,
when first drawn), ``warm`` with the cache the cold run left. ``--before REV`` runs the same measurement with the
``defm_data`` package of a git revision beside the working tree's (one run, side by side).

Run: ``python benchmarks/bench_mixture_open.py [--sources 1000,10000] [--before REV]``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _revisions import REPO, export_revision, run_child  # noqa: E402

_CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
from defm_data.stream import MixtureStream
t1 = time.perf_counter()
stream = MixtureStream(sys.argv[1], index_cache=sys.argv[2])
t2 = time.perf_counter()
it = iter(stream)
first = next(it)
t3 = time.perf_counter()
for _ in range(999):
    next(it)
t4 = time.perf_counter()
print(json.dumps({"import": t1 - t0, "open": t2 - t1, "first": t3 - t2, "thousand": t4 - t2,
                  "samples": stream.epoch_samples}))
"""


def make_sources(root: Path, n: int) -> Path:
    """``n`` set folders and the mixture YAML listing them (``root/mix<n>.yaml``)."""
    sys.path.insert(0, str(REPO / "tests"))
    from _setmaker import make_set

    base = root / "base"
    if not base.exists():
        make_set(base, "base", [2])
    for i in range(n):
        d = root / f"s{i:05d}"
        if not d.exists():
            shutil.copytree(base, d)
            # Copies made within one clock tick share an mtime, and would share one cache entry: every index
            # gets a time of its own, so each source builds its own index as distinct sets would.
            t = 1_700_000_000_000_000_000 + i * 1_000_003
            os.utime(d / "index.parquet", ns=(t, t))
    mix = root / f"mix{n}.yaml"
    mix.write_text("sources:\n" + "".join(f"  - {{name: src{i:05d}, path: s{i:05d}, weight: 1}}\n" for i in range(n)))
    return mix


def measure(pythonpath: Path, mix: Path, cache: Path, timeout: float) -> dict:
    m = run_child(_CHILD, [mix, cache], pythonpath, cwd=mix.parent, timeout=timeout, unfinished="open")
    return {"error": m["error"][:60]} if "error" in m else m


def fmt(m: dict) -> str:
    if "error" in m:
        return f"{m['error']:>40s}"
    return f"open {m['open']:6.2f} s, first {m['first']:5.2f} s, 1000 {m['thousand']:6.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", default="1000,10000")
    ap.add_argument("--before", default=None, help="git revision to compare with (its defm_data package)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds before a measurement is given up")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_mixture_open_") as tmp:
        root = Path(tmp)
        trees = {"this tree": REPO}
        if args.before:
            trees[args.before[:12]] = export_revision(args.before, root / "before")
        print(f"{'sources':>8s} {'cache':>5s}  " + "  ".join(f"{k:>40s}" for k in trees))
        for n in (int(float(x)) for x in args.sources.split(",")):
            mix = make_sources(root / "sets", n)
            caches = {k: root / f"cache-{i}-{n}" for i, k in enumerate(trees)}
            for state in ("cold", "warm"):
                row = [fmt(measure(path, mix, caches[k], args.timeout)) for k, path in trees.items()]
                print(f"{n:>8d} {state:>5s}  " + "  ".join(row), flush=True)


if __name__ == "__main__":
    main()
