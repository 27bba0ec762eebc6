"""``compute_stats`` beside its floor, from one run: decoding the same set with ``iter_samples``.

Rows, interleaved round by round in an order that rotates, so a slow spell of a shared machine slows a round's rows
alike (frames/s: the median round; a ratio: the median of the rounds' own ratios, with their range):

* ``decode``: ``iter_samples`` over the set, the floor, and the same decode of its shards in N processes at once
  (with the executor stats uses), which says how far this machine's cores scale at all;
* ``stats <preset>, cold, 1 worker``: every shard computed, both presets;
* ``stats paper, cold, N workers`` on the same set (``--shards`` ≥ 8 shards) and on a small set;
* ``warm``: every partial reused.

Then the exactness of both presets against a float64 two-pass over every transformed pixel of a subset.

Frames: the bench_loader frames (real Redwood / TUM / SUN / GraspNet depth, cropped, flipped, rescaled; 640×480,
uint16 mm) as the project's shards. To keep the set cheap to build, ``--distinct`` frames are encoded once and
each is stored under several keys; decoding and statistics cost the same per sample either way.

Run: ``python benchmarks/bench_stats.py [--shards 16] [--per-shard 400] [--workers 2] [--rounds 5]``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from _rounds import per_round_ratio, rotated  # noqa: E402
from bench_loader import base_frames, make_frame  # noqa: E402

from defm_data.data.transforms import log1p3  # noqa: E402
from defm_data.format import manifest as mf  # noqa: E402
from defm_data.format.record import encode_sample  # noqa: E402
from defm_data.format.sample import DepthSample  # noqa: E402
from defm_data.format.shards import ShardSink  # noqa: E402
from defm_data.malloc import keep_freed_memory  # noqa: E402
from defm_data.parallel import run_tasks  # noqa: E402
from defm_data.sets.reader import iter_samples, iter_shard  # noqa: E402
from defm_data.sets.stats import compute_stats  # noqa: E402


#: the small set's stats take a fraction of a second: repeated, so that one timing is not all noise
SMALL_REPEATS = 5


def write_set(encoded: list[tuple[dict[str, bytes], dict]], d: Path, shards: int, per_shard: int) -> Path:
    """``shards`` × ``per_shard`` samples cycling through the encoded frames, each under its own key and record."""
    d.mkdir(parents=True)
    sink = ShardSink(d, "bench", max_count=per_shard)
    for i in range(shards * per_shard):
        members, rec = encoded[i % len(encoded)]
        key = f"bench_{i:07d}"
        rec = {**rec, "key": key, "origin": {"path": f"{i:07d}"}}
        sink.add(key, {**members, "json": json.dumps(rec, sort_keys=True, separators=(",", ":")).encode()},
                 {k: rec[k] for k in ("width", "height", "valid_fraction", "depth_min", "depth_median", "depth_max")})
    done, rows = sink.close()
    mf.write_index(d / mf.INDEX_NAME, rows)
    mf.atomic_write_json(d / mf.MANIFEST_NAME, mf.new_manifest(
        source="bench", options={}, curation_options=None, shards=[s.to_json() for s in done], skipped={},
        curation={"kept": shards * per_shard, "dropped": {}}))
    return d


def decode_shard(shard: str) -> int:
    """Decode one shard as ``iter_samples`` does: the floor's work, for the machine's own scaling ceiling."""
    return sum(1 for _ in iter_shard(shard))


def two_pass(set_dir: Path, preset: str, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """float64 two-pass over every pixel of the first ``limit`` samples, one frame in memory at a time."""
    def frames():
        for j, s in enumerate(iter_samples(set_dir)):
            if j >= limit:
                return
            yield np.asarray(log1p3(s["depth"], preset, normalize=False)).reshape(3, -1).astype(np.float64)

    n, sums = 0, [[], [], []]
    for x in frames():
        n += x.shape[1]
        for c in range(3):
            sums[c].append(x[c].sum())
    mean = np.array([math.fsum(v) / n for v in sums])
    sq = [[], [], []]
    for x in frames():
        for c in range(3):
            sq[c].append(((x[c] - mean[c]) ** 2).sum())
    return mean, np.sqrt(np.array([math.fsum(v) / n for v in sq]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", type=int, default=16)
    ap.add_argument("--per-shard", type=int, default=400)
    ap.add_argument("--distinct", type=int, default=64)
    ap.add_argument("--small", type=int, nargs=2, default=[4, 50], metavar=("SHARDS", "PER_SHARD"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--exact-frames", type=int, default=24)
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    args = ap.parse_args()
    keep_freed_memory()  # as every defm-data command runs: floor and ours alike
    bases = base_frames(args.realdata)
    encoded = [encode_sample(DepthSample(origin={"path": str(i)}, codes=make_frame(bases, i), divisor=1000.0),
                             source="bench", key=f"bench_{i:07d}") for i in range(args.distinct)]
    with tempfile.TemporaryDirectory(prefix="bench_stats_") as tmp:
        root = Path(tmp)
        big = write_set(encoded, root / "big", args.shards, args.per_shard)
        small = write_set(encoded, root / "small", *args.small)
        n_big, n_small = args.shards * args.per_shard, args.small[0] * args.small[1]

        def stats(d: Path, **kw) -> None:
            compute_stats(d, root / "stats.json", progress=False, plot=False, **kw)

        def decode() -> None:
            for _ in iter_samples(big):
                pass

        shards = sorted(str(p) for p in big.glob("*.tar"))

        def decode_parallel(processes: int) -> None:
            run_tasks(decode_shard, shards, processes=processes, on_result=lambda i, r: None)

        w = args.workers
        runs = {
            "decode (iter_samples), the floor": (n_big, decode),
            f"decode, {args.workers} processes": (n_big, lambda: decode_parallel(args.workers)),
            "stats paper, cold, 1 worker": (n_big, lambda: stats(big, preset="paper", resume=False)),
            "stats defm, cold, 1 worker": (n_big, lambda: stats(big, preset="defm", resume=False)),
            f"stats paper, cold, {w} workers": (n_big, lambda: stats(big, preset="paper", resume=False, workers=w)),
            "stats paper, warm (partials reused)": (n_big, lambda: stats(big, preset="paper")),
            "small set: stats paper, 1 worker": (n_small * SMALL_REPEATS, lambda: [
                stats(small, preset="paper", resume=False) for _ in range(SMALL_REPEATS)]),
            f"small set: stats paper, {w} workers": (n_small * SMALL_REPEATS, lambda: [
                stats(small, preset="paper", resume=False, workers=w) for _ in range(SMALL_REPEATS)]),
        }
        rates: dict[str, list[float]] = {k: [] for k in runs}
        for r in range(args.rounds):
            for name in rotated(list(runs), r):
                n, fn = runs[name]
                t0 = time.perf_counter()
                fn()
                rates[name].append(n / (time.perf_counter() - t0))
        load = os.getloadavg()[0]
        print(f"compute_stats on {n_big} frames 640x480 in {args.shards} shards ({n_big * 0.3072:.0f} MPix); small set "
              f"{n_small} frames in {args.small[0]} shards, {SMALL_REPEATS} times a row; {args.rounds} rounds, rows "
              f"interleaved in a rotating order; {os.cpu_count()} cores, load average {load:.2f} at the end")
        print("frames/s: the median round; ratios: the median of each round's own ratio (a slow spell of this shared "
              "machine slows a round's rows alike), with their range")

        floor_name = "decode (iter_samples), the floor"
        print(f"{'run':40s} {'frames/s':>9s} {'x decode':>9s} {'range':>12s}")
        for name in runs:
            if not name.startswith("small"):
                m, lo, hi = per_round_ratio(rates[name], rates[floor_name])
                print(f"{name:40s} {np.median(rates[name]):9.1f} {m:9.2f} {lo:6.2f}-{hi:.2f}")
        many, many_lo, many_hi = per_round_ratio(rates[f"stats paper, cold, {w} workers"],
                                                 rates["stats paper, cold, 1 worker"])
        small, small_lo, small_hi = per_round_ratio(rates[f"small set: stats paper, {w} workers"],
                                                    rates["small set: stats paper, 1 worker"])
        ceiling, _, _ = per_round_ratio(rates[f"decode, {w} processes"], rates[floor_name])
        print(f"{w} workers vs 1: {many:.2f}x ({many_lo:.2f}-{many_hi:.2f}) on {args.shards} shards (target >= "
              f"{0.9 * w:.1f}x on idle cores; this machine's ceiling, the decode alone in {w} processes: "
              f"{ceiling:.2f}x); small set {small:.2f}x ({small_lo:.2f}-{small_hi:.2f}; target >= 1)")
        for preset in ("paper", "defm"):
            sub = write_set(encoded, root / f"exact_{preset}", 1, args.exact_frames)
            res = compute_stats(sub, root / "exact.json", preset=preset, progress=False, plot=False, resume=False)
            mean, std = two_pass(sub, preset, args.exact_frames)
            print(f"exactness {preset}: max relative deviation from a float64 two-pass over all "
                  f"{args.exact_frames * 307200 * 3} values: "
                  f"mean {np.max(np.abs(res['mean'] - mean) / np.abs(mean)):.1e}, "
                  f"std {np.max(np.abs(res['std'] - std) / std):.1e}")


if __name__ == "__main__":
    main()
