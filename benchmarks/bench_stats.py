"""``compute_stats`` throughput: cold (every shard computed) with 1 and N workers, warm (all partials reused),
plus where the time goes per frame (decode, log1p3, float64 moments + histograms) and the exactness against a
float64 two-pass over all pixels.

Run: ``python benchmarks/bench_stats.py [--samples 400] [--workers 2] [--preset paper]``. Frames are the
bench_loader frames (real Redwood/TUM/SUN/GraspNet depth, cropped/flipped/rescaled, 640×480), stored as the
project's shards.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_loader import base_frames, make_frame, write_ours  # noqa: E402

from defm_data.sets.reader import iter_samples  # noqa: E402
from defm_data.sets.stats import Moments, compute_stats, depth_partial  # noqa: E402
from defm_data.data.transforms import log1p3  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--per-shard", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    bases = base_frames(args.realdata)
    with tempfile.TemporaryDirectory(prefix="bench_stats_") as tmp:
        root = Path(tmp)
        d = write_ours([make_frame(bases, i) for i in range(args.samples)], root / "set", args.per_shard)
        mpix = args.samples * 640 * 480 / 1e6
        rows = []
        for label, kw in (("cold, 1 worker", {"workers": 1, "resume": False}),
                          (f"cold, {args.workers} workers", {"workers": args.workers, "resume": False}),
                          ("warm (partials reused)", {"workers": 1, "resume": True})):
            t0 = time.perf_counter()
            res = compute_stats(d, root / "stats.json", preset=args.preset, progress=False, plot=False, **kw)
            dt = time.perf_counter() - t0
            rows.append((label, dt, res))
        print(f"compute_stats, {args.samples} frames 640x480 ({mpix:.0f} MPix), preset {args.preset}")
        print(f"{'run':26s} {'seconds':>8s} {'frames/s':>9s} {'MPix/s':>7s}  shards computed/reused")
        for label, dt, res in rows:
            sh = res["shards"]
            print(f"{label:26s} {dt:8.2f} {args.samples / dt:9.1f} {mpix / dt:7.1f}  {sh['computed']}/{sh['reused']}")

        # per-frame breakdown on one process
        depths = []
        t0 = time.perf_counter()
        for s in iter_samples(d, with_seg=False):
            depths.append(s["depth"])
        t_dec = (time.perf_counter() - t0) / len(depths)
        sub = depths[: min(64, len(depths))]
        t0 = time.perf_counter()
        xs = [log1p3(x, args.preset, normalize=False) for x in sub]
        t_tr = (time.perf_counter() - t0) / len(sub)
        t0 = time.perf_counter()
        for x in xs:
            Moments.of(x)
        t_mom = (time.perf_counter() - t0) / len(sub)
        t0 = time.perf_counter()
        depth_partial(sub, lambda b: np.asarray(log1p3(b, args.preset, normalize=False)))
        t_all = (time.perf_counter() - t0) / len(sub)
        print(f"\nper frame: decode {t_dec * 1e3:.2f} ms, log1p3 {t_tr * 1e3:.2f} ms, float64 moments "
              f"{t_mom * 1e3:.2f} ms; whole partial (batched transform + moments + histograms) {t_all * 1e3:.2f} ms")

        # exactness on the full set against a float64 two-pass
        allx = np.concatenate([np.asarray(log1p3(x, args.preset, normalize=False)).reshape(3, -1).astype(np.float64)
                               for x in depths], axis=1)
        mean = allx.mean(axis=1)
        std = np.sqrt(((allx - mean[:, None]) ** 2).mean(axis=1))
        res = rows[-1][2]
        print(f"max |Δmean| {np.abs(np.asarray(res['mean']) - mean).max():.2e}, "
              f"max |Δstd| {np.abs(np.asarray(res['std']) - std).max():.2e} vs float64 two-pass "
              f"(mean {np.round(mean, 5).tolist()}, std {np.round(std, 5).tolist()})")


if __name__ == "__main__":
    main()
