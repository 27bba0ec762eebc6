"""Depth multi-crop throughput per CPU core, beside the decode time of the same frame from our stored format.

Run: ``python benchmarks/bench_multicrop.py [--realdata ../shared/realdata] [--repeat 30]``.

The frame is the real Redwood 640×480 uint16-millimetre frame (open3d_rgbd/depth/00000.png), stored the way the
converters store it (``codec.encode_array`` of the codes, divisor 1000) and decoded with ``depth_from_storage``.
One "sample" is the DeFM recipe: 2 global crops of 224² and 8 local crops of 98² (DINOv2 ViT-L/14 settings), each
resized, flipped, augmented and turned into the three log1p channels. torch and OpenCV are pinned to one thread,
so samples/s is per core: a loader with k workers on k free cores scales about linearly.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from defm_data.format import codec
from defm_data.data.augmentations import DEFAULT_GLOBAL_AUGMENT, DEFAULT_LOCAL_AUGMENT, REGISTRY, DepthAugment
from defm_data.data.multicrop import DepthMultiCrop, resize_hole_aware, resize_nearest
from defm_data.data.transforms import Log1p3Transform, log1p3


def timed_ms(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realdata", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "realdata")
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    path = args.realdata / "open3d_rgbd" / "depth" / "00000.png"
    codes = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if codes is None or codes.dtype != np.uint16:
        raise SystemExit(f"{path}: expected a uint16 depth PNG")
    payload, storage = codec.encode_array(codes)
    storage["divisor"] = 1000.0
    depth = codec.depth_from_storage(payload, storage)
    decode = timed_ms(lambda: codec.depth_from_storage(payload, storage), args.repeat)
    print(f"frame {path.name}: {codes.shape[1]}x{codes.shape[0]}, valid {np.mean(depth > 0):.1%}, "
          f"stored {len(payload) / 1024:.0f} KiB; torch/cv2 threads = 1\n")

    all_on = [cls(p=1.0) for cls in REGISTRY.values()]
    configs = [
        ("defm, nearest, no aug", dict(resample="nearest")),
        ("defm, hole_aware, no aug", dict(resample="hole_aware")),
        ("paper, nearest, no aug", dict(resample="nearest", transform=Log1p3Transform("paper"))),
        ("defm, nearest, default aug", dict(resample="nearest", global_augment=DEFAULT_GLOBAL_AUGMENT,
                                             local_augment=DEFAULT_LOCAL_AUGMENT)),
        ("defm, hole_aware, default aug", dict(resample="hole_aware", global_augment=DEFAULT_GLOBAL_AUGMENT,
                                                local_augment=DEFAULT_LOCAL_AUGMENT)),
        ("defm, nearest, every aug p=1", dict(resample="nearest", global_augment=DepthAugment(all_on),
                                               local_augment=DepthAugment(all_on))),
    ]
    print(f"{'pipeline (2x224 + 8x98 per sample)':38s} {'ms/sample':>10s} {'samples/s/core':>15s} "
          f"{'decode ms':>10s} {'decode share':>13s}")
    for name, kw in configs:
        mc = DepthMultiCrop(**kw)
        rng = np.random.default_rng(0)
        ms = timed_ms(lambda: mc(depth, rng), args.repeat)
        print(f"{name:38s} {ms:10.2f} {1e3 / ms:15.1f} {decode:10.3f} {decode / (decode + ms):13.1%}")

    print(f"\n{'stage (one crop)':38s} {'224² ms':>10s} {'98² ms':>10s}")
    g = resize_nearest(depth[40:440, 60:560], 224, 224)
    loc = resize_nearest(depth[100:250, 200:350], 98, 98)
    rows = [
        ("resize nearest (from 500x400 / 150²)", lambda: resize_nearest(depth[40:440, 60:560], 224, 224),
         lambda: resize_nearest(depth[100:250, 200:350], 98, 98)),
        ("resize hole_aware", lambda: resize_hole_aware(depth[40:440, 60:560], 224, 224),
         lambda: resize_hole_aware(depth[100:250, 200:350], 98, 98)),
        ("log1p3 defm", lambda: log1p3(g, "defm"), lambda: log1p3(loc, "defm")),
        ("log1p3 paper", lambda: log1p3(g, "paper"), lambda: log1p3(loc, "paper")),
    ]
    for op in all_on:
        rows.append((f"aug {op.name} (p=1)", lambda op=op: op(g, np.random.default_rng(0)),
                     lambda op=op: op(loc, np.random.default_rng(0))))
    for name, fg, fl in rows:
        print(f"{name:38s} {timed_ms(fg, args.repeat):10.3f} {timed_ms(fl, args.repeat):10.3f}")


if __name__ == "__main__":
    main()
