"""Conversion throughput: ``convert folder`` beside its floor, and the 2-worker speed-up, from one run.

The floor is the work no converter can avoid, in one process: decode each source PNG and encode it in the stored
format (zstd at the set's level over the raw uint16 codes). Inputs: noisy 640×480 16-bit PNGs made from the real
Redwood / TUM / SUN / GraspNet frames of bench_loader (cropped, flipped, rescaled) plus per-pixel sensor noise, so
neither PNG nor zstd sees repeated frames. Each row converts the same folder into a fresh set; ``--shard-sizes``
covers a set cut into many shards and the default of 1000 samples per shard (1200 frames = one full and one
partial shard). The floor's work is also run split over N processes at once, which says how far this machine's
cores scale at all. Rows run round by round in an order that rotates; frames/s is the median round, and a ratio
the median of the rounds' own ratios, so a slow spell of a shared machine slows both sides of it alike.

The floor's own speed swings by ±15 % between runs on a shared VM (zstd at level 12 lives in the last-level cache,
which the machine's other tenants share), and so does each conversion with it. So one more conversion per shard
size times the floor's two calls inside it: the rest is conversion's own work (reading, summaries, records, tar
members, hashes, index, manifest), and ``decode+encode / total`` is the ratio a conversion has against a floor
running at the same speed as its own decode and encode.

Run: ``python benchmarks/bench_convert.py [--frames 1200] [--shard-sizes 100 1000] [--rounds 1]``.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from _rounds import per_round_ratio, rotated  # noqa: E402
from bench_loader import base_frames, make_frame  # noqa: E402

from defm_data.convert.engine import ConvertSpec, convert  # noqa: E402
from defm_data.format import codec  # noqa: E402
from defm_data.malloc import keep_freed_memory  # noqa: E402
from defm_data.parallel import run_tasks  # noqa: E402


def make_inputs(root: Path, frames: int, realdata: Path) -> list[Path]:
    bases = base_frames(realdata)
    rng = np.random.default_rng(0)
    paths = []
    for i in range(frames):
        f = make_frame(bases, i).astype(np.int32)
        noisy = np.where(f > 0, f + np.round(rng.normal(0.0, 2.0, f.shape)), 0)  # ~2 mm of sensor noise
        p = root / f"seq{i // 300:02d}" / f"{i:05d}.png"
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.clip(noisy, 0, 65535).astype(np.uint16))
        paths.append(p)
    return paths


def floor_seconds(paths: list[Path], level: int) -> float:
    t0 = time.perf_counter()
    _floor_part((paths, level))
    return time.perf_counter() - t0


def _floor_part(task: tuple[list[Path], int]) -> int:
    paths, level = task
    for p in paths:
        codec.encode_array(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), level=level)
    return len(paths)


def floor_parallel_seconds(paths: list[Path], level: int, processes: int) -> float:
    """The floor's work split over ``processes`` at once, with the executor convert uses: how far the cores scale."""
    step = -(-len(paths) // (4 * processes))
    tasks = [(paths[i:i + step], level) for i in range(0, len(paths), step)]
    t0 = time.perf_counter()
    run_tasks(_floor_part, tasks, processes=processes, on_result=lambda i, r: None)
    return time.perf_counter() - t0


def convert_seconds(root: Path, out: Path, workers: int, per_shard: int, level: int) -> float:
    shutil.rmtree(out, ignore_errors=True)
    spec = ConvertSpec(source="folder", root=str(root), out=str(out), options={"scale": 0.001},
                       samples_per_shard=per_shard, zstd_level=level)
    t0 = time.perf_counter()
    convert(spec, workers=workers, progress=False)
    dt = time.perf_counter() - t0
    shutil.rmtree(out)
    return dt


@contextlib.contextmanager
def timing_the_floor_work() -> Iterator[list[float]]:
    """Seconds spent in the floor's two calls (``cv2.imdecode`` of a PNG, ``codec.encode_array``) while inside."""
    spent = [0.0]
    originals = {(cv2, "imdecode"): cv2.imdecode, (codec, "encode_array"): codec.encode_array}

    def timed(fn):
        def call(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                spent[0] += time.perf_counter() - t0
        return call

    for (mod, name), fn in originals.items():
        setattr(mod, name, timed(fn))
    try:
        yield spent
    finally:
        for (mod, name), fn in originals.items():
            setattr(mod, name, fn)


def own_work(root: Path, out: Path, per_shard: int, level: int, frames: int) -> tuple[float, float]:
    """(ms a frame in all, ms a frame in the floor's two calls) of one conversion with one worker."""
    with timing_the_floor_work() as spent:
        total = convert_seconds(root, out, 1, per_shard, level)
    return total / frames * 1e3, spent[0] / frames * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--shard-sizes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--level", type=int, default=codec.DEFAULT_LEVEL)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    args = ap.parse_args()
    keep_freed_memory()  # as every defm-data command runs: floor and ours alike
    with tempfile.TemporaryDirectory(prefix="bench_convert_") as td:
        root = Path(td) / "in"
        paths = make_inputs(root, args.frames, args.realdata)
        mb = sum(p.stat().st_size for p in paths) / 1e6
        w = args.workers
        runs = {"floor (PNG decode + zstd encode, 1 process)": lambda: floor_seconds(paths, args.level),
                f"floor, {w} processes at once": lambda: floor_parallel_seconds(paths, args.level, w)}
        for k in args.shard_sizes:
            runs[f"convert, {k}/shard, 1 worker"] = lambda k=k: convert_seconds(root, Path(td) / "out", 1, k,
                                                                                args.level)
            runs[f"convert, {k}/shard, {w} workers"] = lambda k=k: convert_seconds(root, Path(td) / "out", w, k,
                                                                                 args.level)
        secs: dict[str, list[float]] = {name: [] for name in runs}
        for r in range(args.rounds):
            for name in rotated(list(runs), r):
                secs[name].append(runs[name]())
        print(f"{args.frames} noisy 640x480 16-bit PNGs ({mb:.0f} MB), zstd level {args.level}; "
              f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at the end; {args.rounds} round(s), "
              "rows in a rotating order; frames/s: the median round; ratios: the median of the rounds' own ratios")

        def ratio(a: str, b: str) -> str:
            m, lo, hi = per_round_ratio([1 / t for t in secs[a]], [1 / t for t in secs[b]])
            return f"{m:.2f}" + (f" ({lo:.2f}-{hi:.2f})" if args.rounds > 1 else "")

        floor = "floor (PNG decode + zstd encode, 1 process)"
        print(f"{'run':46s} {'frames/s':>9s} {'x floor':>18s} {'x 1 worker':>18s}")
        for name, v in secs.items():
            one = None
            if name.startswith("convert") and not name.endswith("1 worker"):
                one = name.rsplit(",", 1)[0] + ", 1 worker"
            elif name.startswith("floor,"):
                one = floor  # the machine's own scaling ceiling
            print(f"{name:46s} {args.frames / float(np.median(v)):9.1f} {ratio(name, floor):>18s} "
                  f"{ratio(name, one) if one else '':>18s}")
        print("one worker, the floor's two calls timed inside the conversion:")
        for k in args.shard_sizes:
            total, work = own_work(root, Path(td) / "out", k, args.level, args.frames)
            print(f"  {k}/shard: {total:.2f} ms a frame, of which PNG decode + zstd encode {work:.2f}: conversion's "
                  f"own work {total - work:.2f} ms ({(total - work) / total:.1%}); x a floor at its own speed "
                  f"{work / total:.2f}")

if __name__ == "__main__":
    main()
