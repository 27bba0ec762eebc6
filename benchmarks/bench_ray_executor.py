"""`--executor ray` beside the local executor on the same conversion, from one run.

Converts the same synthetic set (``--count`` frames of 160x128, 4 work units by default) three ways: local with one
process, local with 2 worker processes, and Ray on a local 2-CPU cluster (start and shutdown included, then
also timed with Ray already up), checks that every set has the same shard sha256s, and prints the times side by
side. Run: ``python benchmarks/bench_ray_executor.py [--count 400] [--per-unit 100]``.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format.manifest import load_manifest


def timed_convert(out: Path, count: int, per_unit: int, **kw) -> tuple[float, list[str]]:
    spec = ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=per_unit,
                       options={"count": count, "seed": 1})
    t0 = time.perf_counter()
    convert(spec, progress=False, **kw)
    return time.perf_counter() - t0, [s["sha256"] for s in load_manifest(out)["shards"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--count", type=int, default=400)
    ap.add_argument("--per-unit", type=int, default=100)
    a = ap.parse_args()
    import ray

    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        rows = []
        rows.append(("local, 1 process", *timed_convert(root / "l1", a.count, a.per_unit)))
        rows.append(("local, 2 workers", *timed_convert(root / "l2", a.count, a.per_unit, workers=2)))
        rows.append(("ray, local 2 CPUs (start+stop)", *timed_convert(root / "r1", a.count, a.per_unit,
                                                                       executor="ray")))
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
        t_start = time.perf_counter() - t0
        rows.append(("ray, already running", *timed_convert(root / "r2", a.count, a.per_unit, executor="ray")))
        ray.shutdown()
    ref = rows[0][2]
    print(f"{a.count} synthetic frames 160x128, {a.per_unit} per unit ({-(-a.count // a.per_unit)} units); "
          f"ray.init alone {t_start:.2f} s")
    print(f"{'executor':34s} {'seconds':>8s} {'frames/s':>9s}  same shards")
    for name, t, shas in rows:
        print(f"{name:34s} {t:8.2f} {a.count / t:9.1f}  {shas == ref}")


if __name__ == "__main__":
    main()
