"""Which stored depth encoding? Size and decode time of candidates on real frames, side by side.

Run: ``python benchmarks/bench_codec.py [--realdata ../shared/realdata]``. Integer frames (Redwood, GraspNet, TUM,
SUN RGB-D) are compared as uint16 codes; the Hypersim float frame as float metres (float16 / float32). Prints one
table; the figures in the README come from it.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import zstandard

from defm_data.format import codec


def timed(fn, repeat: int = 30) -> float:
    fn()
    best = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best.append(time.perf_counter() - t0)
    return float(np.median(best)) * 1e3


def candidates_int(codes: np.ndarray):
    png = cv2.imencode(".png", codes)[1].tobytes()
    yield "png16 (cv2 default)", len(png), timed(lambda: cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED))
    for level in (1, 3, 9, 12, 19):
        for filt in ("none", "shuffle"):
            payload, storage = codec.encode_array(codes, filter=filt, level=level)
            yield f"zstd-{level} {filt}", len(payload), timed(lambda: codec.decode_array(payload, storage))
    import zlib
    z = zlib.compress(codes.tobytes(), 6)
    yield "zlib-6 none", len(z), timed(lambda: np.frombuffer(zlib.decompress(z), np.uint16))


def candidates_float(depth: np.ndarray):
    for dt in ("<f2", "<f4"):
        arr = depth.astype(dt)
        for filt in ("none", "shuffle"):
            payload, storage = codec.encode_array(arr, filter=filt, level=12)
            err = np.abs(arr.astype(np.float64) - depth) / np.maximum(depth, 1e-9)
            yield f"zstd-12 {filt} {dt}", len(payload), timed(lambda: codec.decode_array(payload, storage)), float(err.max())
    exr_ok = True
    try:
        png = cv2.imencode(".tiff", depth.astype(np.float32))[1].tobytes()
        yield "tiff f32 (cv2)", len(png), timed(lambda: cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)), 0.0
    except cv2.error:
        exr_ok = False
    del exr_ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--realdata", default=str(Path(__file__).resolve().parents[1].parent / "shared" / "realdata"))
    args = ap.parse_args()
    root = Path(args.realdata)
    frames = {
        "redwood 640x480 mm": root / "open3d_rgbd/depth/00000.png",
        "tum 640x480 1/5000": root / "open3d_rgbd/other_formats/TUM_depth.png",
        "graspnet 1280x720 mm": root / "graspnet/depth.png",
    }
    print(f"{'frame':24s} {'encoding':22s} {'bytes':>9s} {'vs png':>7s} {'decode ms':>10s} {'vs png':>7s}")
    for name, path in frames.items():
        codes = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        rows = list(candidates_int(codes))
        png_b, png_t = rows[0][1], rows[0][2]
        for enc, nbytes, ms in rows:
            print(f"{name:24s} {enc:22s} {nbytes:9d} {nbytes / png_b:7.2f} {ms:10.3f} {png_t / ms:6.1f}x")
    with h5py.File(root / "hypersim/frame.0000.depth_meters.hdf5", "r") as f:
        depth = np.asarray(f["dataset"], dtype=np.float64)
    depth = np.nan_to_num(depth)
    print(f"\n{'frame':24s} {'encoding':22s} {'bytes':>9s} {'decode ms':>10s} {'max rel err':>12s}")
    for enc, nbytes, ms, err in candidates_float(depth):
        print(f"{'hypersim 1024x768 float':24s} {enc:22s} {nbytes:9d} {ms:10.3f} {err:12.2e}")
    # fp16's worst case over the whole required range 0.05–1000 m
    grid = np.geomspace(0.05, 1000, 200001)
    rel = np.abs(grid.astype(np.float16).astype(np.float64) - grid) / grid
    print(f"\nfloat16 max relative error over 0.05–1000 m: {rel.max():.3e} (limit 1e-3)")
    print(f"zstandard {zstandard.__version__}, opencv {cv2.__version__}, numpy {np.__version__}")


if __name__ == "__main__":
    main()
