"""The whole-set passes at scale: time, peak RSS and their growth from 100 k to 1 M samples.

Sets of 16×16 synthetic frames (uint16 mm codes that differ per sample, 1000 per shard) are written straight with
the format's own writer (encode_sample, the shard writer, the streamed index writer), in two processes, and
cached under ``--cache`` (default ``/tmp/defm_bench_scale``) between runs. Each pass runs in a fresh process that
reports its wall and CPU seconds and its peak RSS (VmHWM; with workers, the largest of its workers too), and its
RSS before the pass starts (imports). The time exponent is ``log(t_1M / t_100k) / log(10)`` of CPU seconds (1.0 is
linear); for memory the table prints what the pass adds beyond its imports and how much more that is at 1 M than at
100 k beyond the index's own columns (the Arrow size of ``index.parquet``): about 0 is flat.

Passes: ``verify``, ``verify --no-decode``, ``shard A B`` (merge of two sets of N into 2N), ``shard
--val-fraction 0.05``, ``shard --target-count N/2``, ``stats`` (cold, one worker), ``inspect``, the conversion
plan (``make_plan`` of a ``synthetic`` conversion of N inputs; what it adds to a process) and the stream's cold
index build for one source of N samples.

Run: ``python benchmarks/bench_scale.py [--sizes 100000,1000000] [--passes verify,shard-merge,...]
[--workers 1] [--before REV]``. ``--before REV`` runs each pass with the ``defm_data`` package of a git revision
too, in the same run.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
from _revisions import export_revision, run_child  # noqa: E402

PER_SHARD = 1000
SIDE = 16

_CHILD = r"""
import json, os, resource, shutil, sys, time
from pathlib import Path

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field):
            return int(line.split()[1]) * 1024
    return 0

name, args = sys.argv[1], json.loads(sys.argv[2])
work = Path(args["work"])
from defm_data.malloc import keep_freed_memory
keep_freed_memory()
if name.startswith("verify"):
    from defm_data.sets.verify import verify_set
    shutil.rmtree(Path(args["a"]) / ".defm-verify", ignore_errors=True)  # a cold pass, not an interrupted one's
    kw = {"workers": args["workers"]} if args["workers"] > 1 else {}
    run = lambda: verify_set(args["a"], decode=name == "verify", **kw)
elif name.startswith("shard"):
    from defm_data.sets.setops import build_set
    kw = {"workers": args["workers"]} if args["workers"] > 1 else {}
    inputs = [args["a"], args["b"]] if name == "shard-merge" else [args["a"]]
    opts = {"shard-val": {"val_fraction": 0.05, "val_out": str(work / "val")},
            "shard-target": {"target_count": args["n"] // 2}}.get(name, {})
    run = lambda: build_set(inputs, work / "out", **opts, **kw)
elif name == "stats":
    from defm_data.sets.stats import compute_stats
    shutil.rmtree(Path(args["a"]) / ".stats", ignore_errors=True)
    run = lambda: compute_stats(args["a"], work / "stats.json", workers=args["workers"], plot=False,
                                progress=False, resume=False)
elif name == "inspect":
    from defm_data.sets.inspect_set import summary_lines
    run = lambda: summary_lines(args["a"])
elif name == "plan":
    from defm_data.convert.plan import ConvertSpec, converter_for, make_plan
    spec = ConvertSpec(source="synthetic", root=None, out=str(work / "p"), options={"count": args["n"]})
    conv = converter_for(spec)
    run = lambda: make_plan(spec, conv)
elif name == "stream-index":
    from defm_data.stream.index import SourceIndex
    os.environ["DEFM_STREAM_CACHE"] = str(work / "cache")
    run = lambda: SourceIndex([args["a"]]).arrays()
before = status("VmRSS:")
t0, c0 = time.perf_counter(), time.process_time()
result = run()
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
children = resource.getrusage(resource.RUSAGE_CHILDREN)
ok = getattr(result, "ok", True)
print(json.dumps({"wall": wall, "cpu": cpu + children.ru_utime + children.ru_stime, "peak": status("VmHWM:"),
                  "before": before, "workers_peak": children.ru_maxrss * 1024, "ok": ok}))
"""

PASSES = ("verify", "verify-nodecode", "shard-merge", "shard-val", "shard-target", "stats", "inspect", "plan",
          "stream-index")


def _frame(i: int):
    import numpy as np

    rng = np.random.default_rng(i)
    codes = (500 + (i % 4000) + rng.integers(0, 64, (SIDE, SIDE))).astype(np.uint16)
    codes[0, : i % SIDE] = 0
    return codes


def _write_shard(task: tuple[str, str, int, int, int]) -> dict:
    """Shard ``j`` of a set: samples [lo, hi), written with the format's writer; returns its entry and index."""
    directory, name, j, lo, hi = task
    import pyarrow as pa

    from defm_data.convert.units import index_row
    from defm_data.format.record import encode_sample
    from defm_data.format.sample import DepthSample
    from defm_data.format.shards import ShardSink

    sink = ShardSink(Path(directory), f"{name}-{j:06d}", max_count=10**9)
    for i in range(lo, hi):
        key = f"{name}_{i:08d}"
        members, rec = encode_sample(DepthSample(origin={"path": f"{i:08d}.png"}, codes=_frame(i), divisor=1000.0,
                                                 labels={"class": i % 9}), source=name, key=key, level=3)
        sink.add(key, members, index_row(rec))
    shards, rows = sink.close()
    from defm_data.format.manifest import INDEX_SCHEMA

    cols = {n: [r.get(n) for r in rows] for n in INDEX_SCHEMA.names}
    buf = pa.BufferOutputStream()
    with pa.ipc.new_stream(buf, INDEX_SCHEMA) as w:
        w.write_table(pa.table(cols, schema=INDEX_SCHEMA))
    return {"shard": shards[0].to_json(), "index": buf.getvalue().to_pybytes()}


def build_set(root: Path, name: str, n: int) -> Path:
    """A finished set of ``n`` samples at ``root/<name>-<n>`` (reused when complete)."""
    import pyarrow as pa

    from defm_data.format import manifest as mf
    from defm_data.parallel import run_tasks

    d = root / f"{name}-{n}"
    if (d / mf.MANIFEST_NAME).exists():
        return d
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    tasks = [(str(d), name, j, lo, min(n, lo + PER_SHARD)) for j, lo in enumerate(range(0, n, PER_SHARD))]
    got: dict[int, dict] = {}
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=f"build {d.name}", unit="shard")
    run_tasks(_write_shard, tasks, processes=2, on_result=lambda i, r: (got.__setitem__(i, r), bar.update()))
    bar.close()
    sha = mf.write_index_tables(d / mf.INDEX_NAME, (pa.ipc.open_stream(got[i]["index"]).read_all()
                                                      for i in range(len(tasks))))
    man = mf.new_manifest(source=name, options={}, curation_options=None,
                          shards=[got[i]["shard"] for i in range(len(tasks))], skipped={},
                          curation={"kept": n, "dropped": {}}, index_sha256=sha)
    mf.atomic_write_json(d / mf.MANIFEST_NAME, man)
    return d


def index_columns_bytes(d: Path) -> int:
    import pyarrow.parquet as pq

    return pq.read_table(d / "index.parquet").nbytes


def run_pass(pythonpath: Path, name: str, args: dict) -> dict:
    m = run_child(_CHILD, [name, json.dumps(args)], pythonpath, cwd=Path(args["work"]))
    return {"error": m["error"]} if "error" in m else m


def exponent(small: float, large: float, ratio: float) -> float:
    return math.log(max(large, 1e-9) / max(small, 1e-9)) / math.log(ratio)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="100000,1000000")
    ap.add_argument("--passes", default=",".join(PASSES))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/defm_bench_scale"))
    ap.add_argument("--before", default=None, help="git revision to compare with (its defm_data package)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    a = ap.parse_args()
    sizes = [int(float(x)) for x in a.sizes.split(",")]
    passes = [p for p in a.passes.split(",") if p]
    versions = {"this tree": REPO}
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        if a.before:
            versions[a.before[:12]] = export_revision(a.before, Path(tmp) / "before")
        sets = {n: (build_set(a.cache, "a", n), build_set(a.cache, "b", n)) for n in sizes}
        results: dict = {}
        for name in passes:
            for version, path in versions.items():
                for n in sizes:
                    work = Path(tmp) / f"work-{name}-{n}"
                    shutil.rmtree(work, ignore_errors=True)
                    work.mkdir()
                    got = run_pass(path, name, {"a": str(sets[n][0]), "b": str(sets[n][1]), "n": n,
                                                "workers": a.workers, "work": str(work)})
                    got["index_columns"] = index_columns_bytes(sets[n][0])
                    results.setdefault(name, {}).setdefault(version, {})[n] = got
                    shutil.rmtree(work, ignore_errors=True)
                    _print_row(name, version, n, got)
        print()
        _print_table(results, sizes)
        if a.json:
            a.json.write_text(json.dumps(results, indent=1))


def _print_row(name: str, version: str, n: int, got: dict) -> None:
    if "error" in got:
        print(f"{name:16s} {version:12s} {n:>9d}  error: {got['error']}", flush=True)
        return
    print(f"{name:16s} {version:12s} {n:>9d}  {got['wall']:8.1f} s wall {got['cpu']:8.1f} s CPU  "
          f"peak {max(got['peak'], got['workers_peak']) / 1e6:7.0f} MB (before the pass {got['before'] / 1e6:5.0f} MB)",
          flush=True)


def _added(got: dict) -> float:
    """What the pass adds to its process beyond its imports."""
    return max(got["peak"], got["workers_peak"]) - got["before"]


def _print_table(results: dict, sizes: list[int]) -> None:
    if len(sizes) < 2:
        return
    small, large = sizes[0], sizes[-1]
    ratio = large / small
    print(f"growth from {small} to {large} samples: CPU seconds (this machine's wall clock follows its load); "
          f"peak RSS; what the pass adds beyond its imports, and beyond that the index's own columns (its Arrow size "
          f"at {large}); exponents: 1 = linear, 0 = flat")
    print(f"{'pass':16s} {'version':12s} {'CPU s':>17s} {'peak MB':>15s} {'added MB':>15s} {'index MB':>9s} "
          f"{'t exp':>6s} {'beyond the index':>17s}")
    for name, by_version in results.items():
        for version, by_n in by_version.items():
            a, b = by_n.get(small, {}), by_n.get(large, {})
            if "cpu" not in a or "cpu" not in b:
                continue
            pa_, pb = max(a["peak"], a["workers_peak"]), max(b["peak"], b["workers_peak"])
            beyond = _added(b) - b["index_columns"] - max(0.0, _added(a) - a["index_columns"])
            print(f"{name:16s} {version:12s} {a['cpu']:8.1f} {b['cpu']:8.1f} {pa_ / 1e6:7.0f} {pb / 1e6:7.0f} "
                  f"{_added(a) / 1e6:7.0f} {_added(b) / 1e6:7.0f} {b['index_columns'] / 1e6:9.0f} "
                  f"{exponent(a['cpu'], b['cpu'], ratio):6.2f} {beyond / 1e6:+14.0f} MB")


if __name__ == "__main__":
    main()
