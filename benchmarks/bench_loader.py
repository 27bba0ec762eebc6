"""Loader throughput and shuffle quality: MixtureStream beside webdataset, MosaicML Streaming and LitData.

Run: ``python benchmarks/bench_loader.py [--samples 1500] [--per-shard 100] [--realdata ../shared/realdata]``.

Frames: the real Redwood (3), TUM, SUN RGB-D and GraspNet depth frames from ../shared/realdata, cropped, flipped,
rescaled and jittered into ``--samples`` distinct 640×480 uint16-millimetre frames (a pure function of the seed).
Each system stores the same frames the way its users do — ours: the project's shards (zstd depth + JSON record,
the converter's default level); the others: 16-bit PNG bytes (webdataset ``.png`` members in tar shards, a Mosaic
MDS ``bytes`` column, a LitData ``optimize`` output) — and every loader yields float32 metres (cv2 decode / 1000 for
PNG), shuffled, in one process, in the same run, on a warm page cache. Samples/s is the best of ``--repeat`` full
passes after a warm-up pass; the passes of all loaders are interleaved so machine load affects them alike.

Shuffle quality, per loader's read order of sample ids (storage order = id): the entropy (bits) of the
distribution of ``|id[t+1] − id[t]|`` (the measure Mosaic's simulator uses; a uniform permutation scores
highest) and Spearman's rank correlation between read position and id (0 = no trace of storage order).
"""
from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from defm_data.format import manifest as mf  # noqa: E402
from defm_data.format.record import encode_sample  # noqa: E402
from defm_data.format.sample import DepthSample  # noqa: E402
from defm_data.format.shards import ShardSink  # noqa: E402

H, W = 480, 640


# ------------------------------------------------------------------------------------------------- frames

def base_frames(realdata: Path) -> list[np.ndarray]:
    """Real frames as uint16 millimetres, 480×640."""
    out = []
    for i in range(3):
        out.append(cv2.imread(str(realdata / "open3d_rgbd" / "depth" / f"0000{i}.png"), cv2.IMREAD_UNCHANGED))
    tum = cv2.imread(str(realdata / "open3d_rgbd" / "other_formats" / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    out.append((tum.astype(np.uint32) // 5).astype(np.uint16))  # 1/5000 m → mm
    sun = cv2.imread(str(realdata / "open3d_rgbd" / "other_formats" / "SUN_depth.png"), cv2.IMREAD_UNCHANGED)
    out.append(((sun >> 3) | (sun << 13)).astype(np.uint16))
    g = cv2.imread(str(realdata / "graspnet" / "depth.png"), cv2.IMREAD_UNCHANGED)  # 720×1280
    out.append(cv2.resize(g[:, 160:1120], (W, H), interpolation=cv2.INTER_NEAREST))
    for f in out:
        assert f is not None and f.dtype == np.uint16 and f.shape == (H, W), "unexpected real frame"
    return out


def make_frame(bases: list[np.ndarray], i: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng((seed, i))
    b = bases[i % len(bases)]
    s = rng.uniform(0.7, 1.0)
    h, w = int(H * s), int(W * s)
    y, x = rng.integers(0, H - h + 1), rng.integers(0, W - w + 1)
    f = cv2.resize(b[y:y + h, x:x + w], (W, H), interpolation=cv2.INTER_NEAREST).astype(np.float64)
    if rng.random() < 0.5:
        f = f[:, ::-1]
    # a global depth rescale: distinct values, but the smooth structure (and compressibility) of a real frame
    return np.clip(np.round(f * rng.uniform(0.85, 1.15)), 0, 65535).astype(np.uint16)


# ------------------------------------------------------------------------------------------------- writers

def write_ours(frames: list[np.ndarray], d: Path, per_shard: int) -> Path:
    d.mkdir(parents=True)
    sink = ShardSink(d, "bench", max_count=per_shard)
    for i, f in enumerate(frames):
        key = f"bench_{i:06d}"
        members, rec = encode_sample(DepthSample(origin={"path": f"{i:06d}"}, codes=f, divisor=1000.0),
                                     source="bench", key=key)
        sink.add(key, members, {k: rec[k] for k in ("width", "height", "valid_fraction", "depth_min",
                                                    "depth_median", "depth_max")})
    shards, rows = sink.close()
    mf.write_index(d / mf.INDEX_NAME, rows)
    mf.atomic_write_json(d / mf.MANIFEST_NAME, mf.new_manifest(
        source="bench", options={}, curation_options=None, shards=[s.to_json() for s in shards], skipped={},
        curation={"kept": len(frames), "dropped": {}}))
    return d


def write_wds(pngs: list[bytes], d: Path, per_shard: int) -> list[str]:
    import webdataset as wds

    d.mkdir(parents=True)
    with wds.ShardWriter(str(d / "shard-%05d.tar"), maxcount=per_shard, verbose=0) as w:
        for i, p in enumerate(pngs):
            w.write({"__key__": f"bench_{i:06d}", "png": p})
    return sorted(str(p) for p in d.glob("*.tar"))


def write_mds(pngs: list[bytes], d: Path, per_shard: int) -> Path:
    from streaming import MDSWriter

    avg = sum(len(p) for p in pngs) / len(pngs)
    with MDSWriter(out=str(d), columns={"key": "str", "png": "bytes"}, size_limit=int(avg * per_shard)) as w:
        for i, p in enumerate(pngs):
            w.write({"key": f"bench_{i:06d}", "png": p})
    return d


def _lit_item(path: str) -> dict:
    return {"key": Path(path).stem, "png": Path(path).read_bytes()}


def write_litdata(png_dir: Path, d: Path, per_shard: int) -> Path:
    import litdata

    files = sorted(str(p) for p in png_dir.glob("*.png"))
    litdata.optimize(fn=_lit_item, inputs=files, output_dir=str(d), chunk_size=per_shard, num_workers=1,
                     verbose=False, reorder_files=False)
    return d


# ------------------------------------------------------------------------------------------------- loaders

def png_metres(buf: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0)


def key_id(key: str) -> int:
    return int(str(key).rsplit("_", 1)[1])


def ours(set_dir: Path, buffer: int | None, cache: Path) -> Callable[[int], Iterable[tuple[int, np.ndarray]]]:
    from defm_data.stream import MixtureStream

    def run(epoch: int):
        st = MixtureStream(set_dir, seed=0, epoch=epoch, shuffle_buffer=buffer, index_cache=cache, with_seg=False)
        for s in st:
            yield key_id(s["key"]), s["depth"]
    return run


def wds_loader(urls: list[str]) -> Callable[[int], Iterable[tuple[int, np.ndarray]]]:
    import webdataset as wds

    def run(epoch: int):
        ds = wds.WebDataset(urls, shardshuffle=100, seed=epoch, empty_check=False).shuffle(1000)
        for s in ds:
            yield key_id(s["__key__"]), png_metres(s["png"])
    return run


def mds_loader(d: Path) -> Callable[[int], Iterable[tuple[int, np.ndarray]]]:
    from streaming import StreamingDataset
    from streaming.base.util import clean_stale_shared_memory

    def run(epoch: int):
        clean_stale_shared_memory()
        ds = StreamingDataset(local=str(d), shuffle=True, shuffle_seed=9176 + epoch, batch_size=1)
        for s in ds:
            yield key_id(s["key"]), png_metres(s["png"])
        del ds
        gc.collect()
    return run


def lit_loader(d: Path) -> Callable[[int], Iterable[tuple[int, np.ndarray]]]:
    import litdata

    def run(epoch: int):
        ds = litdata.StreamingDataset(input_dir=str(d), shuffle=True, seed=42 + epoch)
        for s in ds:
            yield key_id(s["key"]), png_metres(s["png"])
    return run


def timed_pass(run: Callable[[int], Iterable[tuple[int, np.ndarray]]], epoch: int) -> float:
    t0 = time.perf_counter()
    k = 0
    for _, depth in run(epoch):
        assert depth.dtype == np.float32 and depth.shape == (H, W)
        k += 1
    return k / (time.perf_counter() - t0)


def measure(loaders: dict[str, Callable], n: int, repeat: int) -> dict[str, tuple[float, list[int]]]:
    """Warm-up pass per loader (page cache, index files, shared memory; also its read order), then ``repeat``
    rounds that time every loader once each, interleaved so a busy machine slows all of them alike."""
    orders = {}
    for name, run in loaders.items():
        orders[name] = [i for i, _ in run(0)]
        assert len(orders[name]) == n, f"{name} yielded {len(orders[name])} of {n} samples"
    best = dict.fromkeys(loaders, 0.0)
    for r in range(repeat):
        for name, run in loaders.items():
            best[name] = max(best[name], timed_pass(run, r + 1))
    return {name: (best[name], orders[name]) for name in loaders}


# ------------------------------------------------------------------------------------------------- shuffle quality

def diff_entropy(order: list[int]) -> float:
    d = np.abs(np.diff(np.asarray(order)))
    _, counts = np.unique(d, return_counts=True)
    p = counts / counts.sum()
    return float(-(p * np.log2(p)).sum())


def spearman(order: list[int]) -> float:
    ids = np.asarray(order, dtype=np.float64)
    ranks = np.argsort(np.argsort(ids)).astype(np.float64)
    return float(np.corrcoef(np.arange(len(ids)), ranks)[0, 1])


def shuffle_at_scale(root: Path, n: int, per_shard: int, only: set[str]) -> dict[str, list[int]]:
    """Read orders of every loader over ``n`` tiny samples (no timing): the shuffle's quality where a 1000-sample
    buffer is small against the dataset, as it is in training."""
    tiny = np.ones((4, 4), np.uint16)
    png = cv2.imencode(".png", tiny)[1].tobytes()
    frames = [tiny] * n
    orders: dict[str, list[int]] = {}
    d = write_ours(frames, root / "s_ours", per_shard)
    if "ours" in only:
        orders["ours (global perm)"] = [i for i, _ in ours(d, None, root / "s_ix")(0)]
    if "ours-block" in only:
        orders["ours (block 1000)"] = [i for i, _ in ours(d, 1000, root / "s_ix")(0)]
    pngs = [png] * n
    if "webdataset" in only:
        import webdataset as wds

        urls = write_wds(pngs, root / "s_wds", per_shard)
        orders["webdataset 1.0.2"] = [key_id(x["__key__"]) for x in wds.WebDataset(
            urls, shardshuffle=100, seed=0, empty_check=False).shuffle(1000)]
    if "mosaic" in only:
        try:
            from streaming import StreamingDataset
            from streaming.base.util import clean_stale_shared_memory

            write_mds(pngs, root / "s_mds", per_shard)
            clean_stale_shared_memory()
            orders["mosaic streaming"] = [key_id(x["key"]) for x in StreamingDataset(
                local=str(root / "s_mds"), shuffle=True, batch_size=1)]
        except ImportError:
            pass
    if "litdata" in only:
        try:
            import litdata

            pdir = root / "s_png"
            pdir.mkdir()
            for i in range(n):
                (pdir / f"bench_{i:06d}.png").write_bytes(png)
            write_litdata(pdir, root / "s_lit", per_shard)
            orders["litdata"] = [key_id(x["key"]) for x in litdata.StreamingDataset(input_dir=str(root / "s_lit"),
                                                                                  shuffle=True)]
        except ImportError:
            pass
    return orders


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1500)
    ap.add_argument("--per-shard", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--shuffle-samples", type=int, default=20000, help="0 skips the shuffle-at-scale table")
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    ap.add_argument("--only", default="ours,ours-block,webdataset,mosaic,litdata")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cv2.setNumThreads(1)
    import torch

    torch.set_num_threads(1)
    only = set(args.only.split(","))
    bases = base_frames(args.realdata)
    with tempfile.TemporaryDirectory(prefix="bench_loader_") as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        frames = [make_frame(bases, i) for i in range(args.samples)]
        pngs = [cv2.imencode(".png", f)[1].tobytes() for f in frames]
        png_dir = root / "png"
        png_dir.mkdir()
        for i, p in enumerate(pngs):
            (png_dir / f"bench_{i:06d}.png").write_bytes(p)
        print(f"{args.samples} distinct 640x480 frames from {len(bases)} real frames; PNG avg "
              f"{np.mean([len(p) for p in pngs]) / 1e3:.0f} kB ({time.perf_counter() - t0:.0f} s)", flush=True)
        loaders: dict[str, tuple[Callable, str]] = {}
        t0 = time.perf_counter()
        ours_dir = write_ours(frames, root / "ours", args.per_shard)
        size = sum(p.stat().st_size for p in ours_dir.glob("*.tar"))
        print(f"ours written: {size / 1e6:.1f} MB ({time.perf_counter() - t0:.0f} s)", flush=True)
        if "ours" in only:
            loaders["ours (global perm)"] = (ours(ours_dir, None, root / "ix"), "zstd shards, pread by offset")
        if "ours-block" in only:
            loaders["ours (block 1000)"] = (ours(ours_dir, 1000, root / "ix"), "shard order + 1000-sample blocks")
        if "webdataset" in only:
            urls = write_wds(pngs, root / "wds", args.per_shard)
            loaders["webdataset 1.0.2"] = (wds_loader(urls), "png tar, shardshuffle=100 + shuffle(1000)")
        skipped = []
        if "mosaic" in only:
            try:
                import streaming

                write_mds(pngs, root / "mds", args.per_shard)
                loaders[f"mosaic streaming {streaming.__version__}"] = (mds_loader(root / "mds"), "MDS bytes, py1e")
            except ImportError as e:
                skipped.append(f"mosaicml-streaming not installed ({e})")
        if "litdata" in only:
            try:
                import litdata

                write_litdata(png_dir, root / "lit", args.per_shard)
                loaders[f"litdata {litdata.__version__}"] = (lit_loader(root / "lit"), "optimize() chunks, shuffle")
            except ImportError as e:
                skipped.append(f"litdata not installed ({e})")
        measured = measure({k: v[0] for k, v in loaders.items()}, args.samples, args.repeat)
        results = {name: (*measured[name], loaders[name][1]) for name in loaders}
        rng_order = np.random.default_rng(0).permutation(args.samples).tolist()
        ref = results.get("ours (global perm)", (None,))[0]
        print(f"\nthroughput, one process, float32 metres out ({args.samples} frames 640x480, {args.per_shard}/shard)")
        print(f"{'loader':28s} {'samples/s':>10s} {'ours/this':>10s} {'|diff| entropy':>15s} {'spearman':>9s}  storage")
        for name, (rate, order, note) in results.items():
            ratio = f"{ref / rate:9.2f}x" if ref else "-"
            print(f"{name:28s} {rate:10.0f} {ratio:>10s} {diff_entropy(order):15.2f} {spearman(order):9.3f}  {note}")
        print(f"{'(uniform permutation)':28s} {'':10s} {'':10s} {diff_entropy(rng_order):15.2f} "
              f"{spearman(rng_order):9.3f}  reference")
        print(f"{'(storage order)':28s} {'':10s} {'':10s} {diff_entropy(list(range(args.samples))):15.2f} "
              f"{1.0:9.3f}  reference")
        for s in skipped:
            print("skipped:", s)
        if args.shuffle_samples:
            orders = shuffle_at_scale(root, args.shuffle_samples, args.per_shard, only)
            n = args.shuffle_samples
            print(f"\nshuffle quality over {n} samples ({n // args.per_shard} shards of {args.per_shard}); "
                  "max |diff| entropy ~ that of a uniform permutation")
            print(f"{'loader':28s} {'|diff| entropy':>15s} {'spearman':>9s} {'same shard as previous':>23s}")
            ref_orders = {**orders, "(uniform permutation)": np.random.default_rng(0).permutation(n).tolist()}
            for name, order in ref_orders.items():
                assert sorted(order) == list(range(n)), f"{name}: not one pass over the samples"
                same = float(np.mean(np.diff(np.asarray(order) // args.per_shard) == 0))
                print(f"{name:28s} {diff_entropy(order):15.2f} {spearman(order):9.3f} {same:23.3f}")


if __name__ == "__main__":
    main()
