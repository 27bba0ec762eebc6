"""``defm-data report`` on a large set: seconds and peak RSS, beside the floor of reading its index.

The set: ``--samples`` tiny frames (16×16 uint16 mm; 499 distinct random frames with 0–40 % holes and nine labels,
each sample with its own key, origin and record), 1000 to a shard, made with the format's own writer
(``ShardSink`` + ``encode_sample``, as the converters write) and kept under ``--root`` for later runs. Each figure comes from a fresh process (imports excluded from the seconds; peak RSS above what the
process held before the call):

* ``floor``: the whole index's columns the report needs, read into memory with pyarrow, and numpy's quantiles of
  the four summary columns (what an in-memory report would do, without the grid or the page);
* ``inspect``: ``defm-data inspect``'s summary (reads the whole index table);
* ``report``: ``build_report`` with its defaults (16 grid samples, 256 records), written to a file.

``--tile K`` adds a set of K × the largest set's samples made cheaply: its shards hard-linked under K names each and
its index repeated (every key K times), for the time and memory of a large index.

Run: ``python benchmarks/bench_report.py [--samples 100000] [--also 1000000] [--tile 10] [--root /tmp/bench-report]``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_DISTINCT = 499  # distinct frames in a benchmark set

_CHILD = r"""
import json, sys, time
kind, set_dir, out = sys.argv[1:4]

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) * 1024
    return 0

import numpy as np, pyarrow.parquet as pq
from defm_data.report.build import build_report
from defm_data.sets.inspect_set import summary_lines
base = status("VmRSS:")
t0 = time.perf_counter()
if kind == "floor":
    t = pq.read_table(f"{set_dir}/index.parquet", columns=["key", "shard", "offset", "size", "width", "height",
                      "valid_fraction", "depth_min", "depth_median", "depth_max", "split", "label"])
    qs = [np.quantile(np.asarray(t[c], np.float64), [0, .01, .05, .5, .95, .99, 1])
          for c in ("valid_fraction", "depth_min", "depth_median", "depth_max")]
elif kind == "inspect":
    summary_lines(set_dir)
else:
    build_report(set_dir, out, progress=False)
print(json.dumps({"seconds": time.perf_counter() - t0, "peak_rss": status("VmHWM:") - base}))
"""


def make_set(directory: Path, n: int, per_shard: int = 1000) -> Path:
    """``n`` 16×16 samples at ``directory`` (reused when a finished set of that size is already there)."""
    sys.path.insert(0, str(REPO))
    import numpy as np

    from defm_data.format import manifest as mf
    from defm_data.format.record import encode_sample
    from defm_data.format.sample import DepthSample, Intrinsics
    from defm_data.format.shards import ShardSink
    from defm_data.convert.units import index_row

    if (directory / mf.MANIFEST_NAME).exists() and mf.load_manifest(directory)["num_samples"] == n:
        return directory
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    frames = []  # a few hundred distinct frames, encoded once; each sample gets its own key and record
    for f in range(_DISTINCT):
        codes = np.exp(rng.uniform(np.log(400), np.log(40000), (16, 16))).astype(np.uint16)
        codes[rng.random((16, 16)) < rng.uniform(0, 0.4)] = 0
        s = DepthSample(codes=codes, divisor=1000.0, origin={"path": "-"}, intrinsics=Intrinsics(12.0, 12.0, 7.5, 7.5),
                        sensor="bench", labels={"class": f % 9})
        frames.append(encode_sample(s, source="bench", key="k", level=1))
    shards, rows = [], []
    t0 = time.perf_counter()
    for j in range(0, n, per_shard):
        sink = ShardSink(directory, f"bench-{j // per_shard:06d}", max_count=10**9)
        for i in range(j, min(n, j + per_shard)):
            members, rec = frames[i % _DISTINCT]
            key = f"bench_{i:08d}"
            rec = dict(rec, key=key, origin={"path": f"frames/{i:08d}.png"})
            members = dict(members, json=json.dumps(rec, sort_keys=True, separators=(",", ":")).encode())
            sink.add(key, members, index_row(rec))
        got, r = sink.close()
        shards += [s.to_json() for s in got]
        rows += r
    mf.write_index(directory / mf.INDEX_NAME, rows)
    man = mf.new_manifest(source="bench", options={"frames": "16x16"}, curation_options=None, shards=shards,
                          skipped={}, curation={"kept": n, "dropped": {}})
    mf.atomic_write_json(directory / mf.MANIFEST_NAME, man)
    print(f"made {n} samples in {time.perf_counter() - t0:.0f} s at {directory}", flush=True)
    return directory


def tile_set(src: Path, k: int, dest: Path) -> Path:
    """A set of ``k`` × ``src``'s samples: its shards hard-linked under ``k`` names each, its index rows repeated
    with those names (every key ``k`` times: for the memory and time of a large index, not for its numbers)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    sys.path.insert(0, str(REPO))
    from defm_data.format import manifest as mf

    m = mf.load_manifest(src)
    if (dest / mf.MANIFEST_NAME).exists() and mf.load_manifest(dest)["num_samples"] == k * m["num_samples"]:
        return dest
    dest.mkdir(parents=True, exist_ok=True)
    table = pq.read_table(src / mf.INDEX_NAME)
    shards, parts = [], []
    for c in range(k):
        for sh in m["shards"]:
            name = f"t{c:02d}-{sh['path']}"
            if not (dest / name).exists():
                os.link(src / sh["path"], dest / name)
            shards.append(dict(sh, path=name))
        parts.append(table.set_column(table.schema.get_field_index("shard"), "shard",
                                      pc.binary_join_element_wise(f"t{c:02d}-", table["shard"], "")))
    with pq.ParquetWriter(dest / mf.INDEX_NAME, table.schema) as w:
        for t in parts:
            w.write_table(t)
    man = dict(m, shards=shards, num_samples=k * m["num_samples"], total_bytes=k * m["total_bytes"])
    mf.atomic_write_json(dest / mf.MANIFEST_NAME, man)
    return dest


def measure(kind: str, set_dir: Path, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _CHILD, kind, str(set_dir), str(out)], env=env, capture_output=True,
                       text=True)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode or not lines:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1][:80]}
    return json.loads(lines[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--also", type=int, nargs="*", default=[], help="more set sizes (flat memory)")
    ap.add_argument("--root", type=Path, default=Path("/tmp/bench-report"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--tile", type=int, default=0, help="also a set of this many times the largest set's samples, "
                    "its shards linked under new names and its index repeated (a large index cheaply)")
    args = ap.parse_args()
    print(f"{'samples':>10s} {'run':8s} {'seconds (best of rounds)':>26s} {'peak RSS MB':>12s}")
    sizes = [args.samples, *args.also]
    for n in sizes + ([args.tile * max(sizes)] if args.tile else []):
        d = (make_set(args.root / f"set-{n}", n) if n in sizes else
             tile_set(args.root / f"set-{max(sizes)}", args.tile, args.root / f"set-{n}-tiled"))
        for kind in ("floor", "inspect", "report"):
            runs = [measure(kind, d, args.root / f"report-{n}.html") for _ in range(args.rounds)]
            ok = [r for r in runs if "error" not in r]
            if not ok:
                print(f"{n:>10d} {kind:8s} failed: {runs[0]['error']}")
                continue
            best = min(ok, key=lambda r: r["seconds"])
            spread = ", ".join(f"{r['seconds']:.2f}" for r in ok)
            print(f"{n:>10d} {kind:8s} {best['seconds']:>10.2f} ({spread}) {max(r['peak_rss'] for r in ok) / 1e6:>10.0f}")
        size = (args.root / f"report-{n}.html").stat().st_size
        print(f"{'':>10s} report file {size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
