"""The two depth → model-input orders side by side on real 640×480 frames with holes, resized to 224 (the size
every DeFM model is evaluated at): how far apart the inputs are, and what each costs per frame on one core.

Run: ``python benchmarks/bench_input_orders.py [--realdata ../shared/realdata] [--size 224] [--repeat 20]``.

``metres``: the metres resized with centre-aligned nearest neighbour, then the preset (our multi-crop's order, the
default for models trained here). ``release``: the preset's channels at native size, torchvision's bilinear
antialiased resize of the 3-channel tensor, then the normalisation (the authors' order, the default for released
checkpoints). Differences are in normalised input units (the model sees them directly).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from bench_multicrop import timed_ms  # the sibling benchmark's median-of-N timer
from defm_data.data.transforms import prepare_input

FRAMES = {  # file under realdata: metres per code
    "open3d_rgbd/depth/00000.png": 1e-3,
    "open3d_rgbd/depth/00001.png": 1e-3,
    "open3d_rgbd/depth/00002.png": 1e-3,
    "open3d_rgbd/other_formats/TUM_depth.png": 1 / 5000,
    "open3d_rgbd/other_formats/SUN_depth.png": 1e-3,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realdata", type=Path, default=Path(__file__).resolve().parents[1].parent / "shared" / "realdata")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    print("| frame | holes | preset | max abs diff | mean abs diff | pixels > 0.1 | metres ms | release ms |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for rel, scale in FRAMES.items():
        raw = cv2.imread(str(a.realdata / rel), cv2.IMREAD_UNCHANGED)
        d = raw.astype(np.float32) * np.float32(scale)
        for preset in ("defm", "paper"):
            x_m = prepare_input([d], a.size, preset, order="metres")
            x_r = prepare_input([d], a.size, preset, order="release")
            diff = (x_m - x_r).abs()
            t_m = timed_ms(lambda: prepare_input([d], a.size, preset, order="metres"), a.repeat)
            t_r = timed_ms(lambda: prepare_input([d], a.size, preset, order="release"), a.repeat)
            print(f"| {Path(rel).name} {d.shape[1]}×{d.shape[0]} | {(d == 0).mean():.1%} | {preset} "
                  f"| {diff.max():.2f} | {diff.mean():.3f} | {(diff > 0.1).float().mean():.1%} "
                  f"| {t_m:.2f} | {t_r:.2f} |")


if __name__ == "__main__":
    main()
