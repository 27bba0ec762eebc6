"""Curation at scale: dedup plus a 3-level balanced selection over N × 384 memory-mapped embeddings.

The embeddings are generated once into float16 ``.f16`` files (``--data``, default a temporary folder): 1000
concepts with Zipf-like sizes, 20 % of the rows near-copies of a row shortly before them (video-like), the
rest spread around their concept. Each size runs in a fresh process: ``curate(dedup_eps=0.02,
target_count=N/3)`` with ``--workers`` processes, timed from the call to its return, with the process's peak
RSS (VmHWM: it counts the memory-mapped embedding pages the process touched, as the kernel does). Beside it,
in the same process, the floor every embedding-space curation pays: one pass reading every row as a float32
unit vector. The growth exponent is ``log(t_big / t_small) / log(N_big / N_small)``.

Run: ``python benchmarks/bench_curate_scale.py [--sizes 100000,1000000] [--workers 2] [--data DIR]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DIM = 384

_CHILD = r"""
import json, sys, time
import numpy as np
import pyarrow as pa
path, n, workers = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
from defm_data.curate.config import CurateConfig
from defm_data.curate.embeddings import MixtureEmbeddings
from defm_data.curate.executor import Runner
from defm_data.curate.pipeline import curate
from defm_data.curate.vectors import iter_unit_chunks

def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) * 1024

vec = np.memmap(path, np.float16, "r", shape=(n, 384))
keys = pa.array([f"bench/{i:010d}" for i in range(n)], pa.string())
emb = MixtureEmbeddings(("bench",), np.zeros(n, np.int32), keys, vec, np.zeros(n, np.uint8), np.ones(n, np.float32),
                        f"bench-{n}")
t = time.perf_counter()
s = 0.0
for _, u in iter_unit_chunks(vec, np.arange(n)):
    s += float(u[:, 0].sum())
floor = time.perf_counter() - t
before = hwm()
t = time.perf_counter()
r = curate(emb, CurateConfig(dedup_eps=0.02, target_count=n // 3), runner=Runner(workers=workers))
sec = time.perf_counter() - t
print(json.dumps({"n": n, "seconds": sec, "floor_seconds": floor, "peak_rss": hwm(), "rss_before": before,
                  "reasons": np.bincount(r.reason, minlength=7).tolist(), "stats": r.stats,
                  "entropy": {k: [v["before_normalised"], v["after_normalised"]] for k, v in r.entropy.items()}}))
"""


def generate(path: Path, n: int, seed: int = 0) -> None:
    if path.exists() and path.stat().st_size == n * DIM * 2:
        return
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((1000, DIM)).astype(np.float32)
    p = 1.0 / np.arange(1, 1001) ** 1.1
    p /= p.sum()
    tmp = path.with_suffix(".tmp")
    mm = np.memmap(tmp, np.float16, "w+", shape=(n, DIM))
    for a in range(0, n, 65536):
        m = min(65536, n - a)
        x = centres[rng.choice(1000, m, p=p)] + 1.2 * rng.standard_normal((m, DIM)).astype(np.float32)
        copy = rng.random(m) < 0.2
        src = np.maximum(np.arange(m) - rng.integers(1, 50, m), 0)
        x[copy] = x[src[copy]] + 0.05 * rng.standard_normal((int(copy.sum()), DIM)).astype(np.float32)
        mm[a:a + m] = x
    mm.flush()
    del mm
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--data", type=Path, default=None)
    a = ap.parse_args()
    sizes = [int(float(s)) for s in a.sizes.split(",")]
    data = a.data or Path(tempfile.mkdtemp(prefix="defm-curate-bench-"))
    data.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sizes:
        path = data / f"emb_{n}.f16"
        generate(path, n)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        out = subprocess.run([sys.executable, "-c", _CHILD, str(path), str(n), str(a.workers)], env=env,
                             capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"N={n:>9,}: curate {r['seconds']:7.1f} s (floor {r['floor_seconds']:5.1f} s, "
              f"{r['seconds'] / r['floor_seconds']:.0f}x), peak RSS {r['peak_rss'] / 2**30:.2f} GiB; "
              f"reasons {r['reasons']}; {r['stats']}; entropy {r['entropy']}", flush=True)
    for (p, q) in zip(rows, rows[1:]):
        k = math.log(q["seconds"] / p["seconds"]) / math.log(q["n"] / p["n"])
        print(f"{p['n']:,} -> {q['n']:,}: time x{q['seconds'] / p['seconds']:.2f} for x{q['n'] / p['n']:.0f} rows: "
              f"exponent {k:.3f}; RSS x{q['peak_rss'] / p['peak_rss']:.2f}")


if __name__ == "__main__":
    main()
