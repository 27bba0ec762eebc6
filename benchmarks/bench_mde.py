"""MDE converter throughput: images/s and where the time goes (decode + preprocess vs model), side by side.

Run: ``python benchmarks/bench_mde.py [--model CHECKPOINT_DIR] [--device cpu|cuda] [--images 64]``.
It writes ImageNet-sized JPEGs (500×375 and 375×500, smooth random content) to a temporary folder and converts
them with the ``mde`` converter. The tiny random Depth Anything V2 always runs (so decode cost shows up on its
own); ``--small-arch`` adds Depth Anything V2 Small's architecture with random weights (the real model's cost
without a download) and ``--model`` a real checkpoint. Columns:

* ``pipeline img/s``: ``read_unit`` over all images (loader threads + batched model), no shard writing;
* ``engine img/s``: the whole ``convert`` (plan, encode, zstd, shards, manifest);
* ``decode ms/img``: loader-thread time per image (read + JPEG decode + checks + processor resize/normalise);
* ``model ms/img``: main-thread time per image in forward + resize + mapping (device sync included);
* ``decode share``: decode / (decode + model) of the summed work; ``stall``: the share of pipeline wall time
  the model waited for decoded images (0 = decoding fully hidden behind the model).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def make_images(root: Path, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for i in range(n):
        h, w = (375, 500) if i % 3 else (500, 375)
        d = root / f"n{i % 4:08d}"
        d.mkdir(parents=True, exist_ok=True)
        small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        img = np.clip(img.astype(np.int16) + rng.integers(-12, 13, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / f"img_{i:05d}.JPEG"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])


def save_random_small(path: Path) -> Path:
    """Depth Anything V2 *Small*'s architecture (ViT-S/14 DINOv2, DPT neck, 518 px processor) with random weights:
    the real model's compute cost, no download."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, DPTImageProcessor

    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(DepthAnythingConfig()).save_pretrained(path)
    DPTImageProcessor(size={"height": 518, "width": 518}, keep_aspect_ratio=True, ensure_multiple_of=14,
                      do_pad=False, image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225],
                      resample=3).save_pretrained(path)
    return path


def run_pipeline(root: Path, opts: dict) -> tuple[float, dict]:
    from defm_data.convert.converter import get_converter

    cls = get_converter("mde")
    conv = cls(root, cls.Options(**opts))
    items = conv.items()
    conv.read(items[0]).__next__()  # load the model and warm up outside the timing
    conv.timing.update({"decode_s": 0.0, "wait_s": 0.0, "model_s": 0.0, "images": 0, "batches": 0})
    t0 = time.perf_counter()
    n = 0
    for _, samples in conv.read_unit(items):
        n += sum(1 for _ in samples)
    wall = time.perf_counter() - t0
    return n / wall, {**conv.timing, "wall_s": wall}


def run_engine(root: Path, out: Path, opts: dict) -> float:
    from defm_data.convert import engine, units

    units.reset_converter_cache()
    s = engine.convert(engine.ConvertSpec(source="mde", root=str(root), out=str(out), options=opts), progress=False,
                       overwrite=True)
    return s.num_samples / s.seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", help="a real checkpoint directory (or hub id when online) to time as well")
    ap.add_argument("--images", type=int, default=64)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--precision", default="auto")
    ap.add_argument("--batch-sizes", default="1,8,32")
    ap.add_argument("--loader-threads", type=int, default=min(8, os.cpu_count() or 1))
    ap.add_argument("--no-engine", action="store_true", help="skip the end-to-end convert runs")
    ap.add_argument("--small-arch", action="store_true",
                    help="also time Depth Anything V2 Small's architecture with random weights (518 px input)")
    args = ap.parse_args()

    from defm_data.convert.sources.mde import save_tiny_random_checkpoint

    tmp = Path(tempfile.mkdtemp(prefix="bench_mde_"))
    root = tmp / "images"
    make_images(root, args.images)
    models = [("tiny-random (70 px)", str(save_tiny_random_checkpoint(tmp / "tiny")))]
    if args.small_arch:
        models.append(("DAV2-S arch (518 px)", str(save_random_small(tmp / "small"))))
    if args.model:
        models.append((Path(args.model).name or args.model, args.model))
    import torch

    print(f"{args.images} JPEGs 500×375/375×500, device {args.device}, torch threads {torch.get_num_threads()}, "
          f"loader threads {args.loader_threads}, CPUs {os.cpu_count()}")
    head = (f"{'model':24s} {'batch':>5s} {'pipeline img/s':>14s} {'engine img/s':>12s} {'decode ms/img':>13s} "
            f"{'model ms/img':>12s} {'decode share':>12s} {'stall':>6s}")
    print(head)
    print("-" * len(head))
    for label, model in models:
        for bs in (int(b) for b in args.batch_sizes.split(",")):
            opts = {"model": model, "batch_size": bs, "device": args.device, "precision": args.precision,
                    "loader_threads": args.loader_threads}
            rate, t = run_pipeline(root, opts)
            eng = float("nan") if args.no_engine else run_engine(root, tmp / "out", opts)
            n = max(1, t["images"])
            dec, mod = t["decode_s"] / n * 1e3, t["model_s"] / n * 1e3
            print(f"{label:24s} {bs:5d} {rate:14.1f} {eng:12.1f} {dec:13.2f} {mod:12.2f} "
                  f"{dec / (dec + mod):12.0%} {t['wait_s'] / t['wall_s']:6.0%}")


if __name__ == "__main__":
    main()
