"""Conversion throughput: the `folder` converter beside its floor, and the 2-worker speed-up, from one run.

The floor is the work no converter can avoid: decode each source PNG and encode it in the stored format.
Inputs: the real Redwood / TUM / GraspNet frames, each written N times with a small per-copy offset (so zstd
cannot cheat on identical files). Run: ``python benchmarks/bench_convert.py [--copies 60]``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from defm_data.format import codec
from defm_data.convert.engine import ConvertSpec, convert

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def make_inputs(root: Path, copies: int) -> list[Path]:
    frames = [REALDATA / "open3d_rgbd/depth/00000.png", REALDATA / "open3d_rgbd/depth/00001.png",
              REALDATA / "open3d_rgbd/other_formats/TUM_depth.png", REALDATA / "graspnet/depth.png"]
    paths = []
    for f in frames:
        base = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        for i in range(copies):
            a = np.where(base > 0, base + i, 0).astype(np.uint16)
            p = root / f.stem / f"{i:05d}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), a)
            paths.append(p)
    return paths


def floor_rate(paths: list[Path], level: int) -> float:
    t0 = time.perf_counter()
    for p in paths:
        a = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        codec.encode_array(a, level=level)
    return len(paths) / (time.perf_counter() - t0)


def convert_rate(root: Path, out: Path, workers: int, level: int) -> float:
    if out.exists():
        shutil.rmtree(out)
    spec = ConvertSpec(source="folder", root=str(root), out=str(out), options={"scale": 0.001},
                       samples_per_shard=50, zstd_level=level)
    t0 = time.perf_counter()
    s = convert(spec, workers=workers, progress=False)
    return s.num_samples / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--copies", type=int, default=60)
    ap.add_argument("--levels", type=int, nargs="+", default=[3, 12])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as td:
        root = Path(td) / "in"
        paths = make_inputs(root, args.copies)
        px = sum(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).size for p in paths) / len(paths)
        print(f"{len(paths)} real-derived frames, mean {px / 1e3:.0f} kpx; {os.cpu_count()} cores")
        print(f"{'zstd level':>10s} {'floor f/s':>10s} {'1 worker':>10s} {'/floor':>7s} {'2 workers':>10s} {'speed-up':>9s}")
        for level in args.levels:
            fl = floor_rate(paths, level)
            r1 = convert_rate(root, Path(td) / "o1", 1, level)
            r2 = convert_rate(root, Path(td) / "o2", 2, level)
            print(f"{level:10d} {fl:10.1f} {r1:10.1f} {r1 / fl:7.2f} {r2:10.1f} {r2 / r1:8.2f}x")


if __name__ == "__main__":
    main()
