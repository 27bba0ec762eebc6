"""``log1p3`` per 640×480 frame on one core, both presets, numpy and torch input, beside its floor.

The floor is the work no implementation of either preset can avoid: torch's ``log1p`` over the frame (the one
transcendental, and the one whose bits the release fixes) written into the third output channel, plus one
division into each of the other two. ``numpy steps`` run the kernels without their fused C steps, as an install
without a C compiler does; ``masked`` is the paper preset written with full-image masks (its definition), for scale.
Variants are interleaved round by round, in an order that rotates, so a busy machine slows them alike;
the figure is the median round's CPU time (steal time on a shared VM is not counted), run twice: with
glibc's default malloc, where freed output buffers return to the OS and fresh ones fault in page by page (a
process of your own that has not called ``defm_data.keep_freed_memory()``), and then as every ``defm-data``
command and loader worker runs it, with malloc told to keep freed memory (:mod:`defm_data.malloc`). Frames: the real Redwood / TUM / SUN / GraspNet depth of bench_loader, cropped and
rescaled, in metres.

Run: ``python benchmarks/bench_transforms.py [--frames 24] [--rounds 15]``.
"""
from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from _rounds import rotated  # noqa: E402
from bench_loader import base_frames, make_frame  # noqa: E402

from defm_data import malloc  # noqa: E402
from defm_data.data import log1p3_cpu  # noqa: E402
from defm_data.data.transforms import _paper_channels_masked, log1p3  # noqa: E402
from defm_data.malloc import keep_freed_memory  # noqa: E402


FLOOR = "floor (log1p + 3 channel writes)"


def floor(depth: torch.Tensor) -> torch.Tensor:
    out = torch.empty((3, *depth.shape))
    lg = torch.log1p(depth, out=out[2])
    torch.div(lg, math.log1p(100.0), out=out[0])
    torch.div(lg, math.log1p(10.0), out=out[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--realdata", type=Path, default=REPO.parent / "shared" / "realdata")
    args = ap.parse_args()
    torch.set_num_threads(1)
    bases = base_frames(args.realdata)
    frames = [make_frame(bases, i).astype(np.float32) / np.float32(1000.0) for i in range(args.frames)]
    tensors = [torch.from_numpy(f) for f in frames]
    variants = {
        FLOOR: lambda: [floor(t) for t in tensors],
        "paper, numpy in": lambda: [log1p3(f, "paper") for f in frames],
        "paper, torch in": lambda: [log1p3(t, "paper") for t in tensors],
        "defm, numpy in": lambda: [log1p3(f, "defm") for f in frames],
        "defm, torch in": lambda: [log1p3(t, "defm") for t in tensors],
        "paper, torch in, numpy steps": lambda: numpy_steps(lambda: [log1p3(t, "paper") for t in tensors]),
        "defm, torch in, numpy steps": lambda: numpy_steps(lambda: [log1p3(t, "defm") for t in tensors]),
        "paper, masked definition": lambda: [_paper_channels_masked(t[None], None) for t in tensors],
    }
    for fn in variants.values():
        fn()  # warm-up
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"log1p3 on {len(frames)} real-derived 640x480 frames, 1 thread, CPU time of this process, median of "
          f"{args.rounds} interleaved rounds (load average {load:.2f}, {os.cpu_count()} cores)")
    tuned = [k for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "GLIBC_TUNABLES", "LD_PRELOAD")
             if k in os.environ]
    print("\n* malloc as this process's environment configures it: "
          + (f"tuned by {', '.join(tuned)}" if tuned else
             "glibc's default, where freed output buffers go back to the OS and fresh ones fault in"))
    report(variants, args.rounds)
    kept = keep_freed_memory()
    print(f"\n* as defm-data's commands and loader workers run it, malloc keeping freed memory (defm_data.malloc: "
          f"M_MMAP_THRESHOLD {malloc.MMAP_THRESHOLD >> 20} MiB, M_TRIM_THRESHOLD {malloc.TRIM_THRESHOLD >> 20} MiB)"
          + ("" if kept else ": NOT APPLIED here (not glibc, tuned by the environment, or opted out)"))
    report(variants, args.rounds)


def numpy_steps(run):
    """``run()`` with the kernels' numpy steps instead of the fused C ones, as an install without a C compiler."""
    fused, log1p3_cpu._fused = log1p3_cpu._fused, None
    try:
        return run()
    finally:
        log1p3_cpu._fused = fused


def report(variants: dict, rounds: int) -> None:
    """Per variant: median CPU ms per frame over interleaved rounds (each round keeps its outputs, as a batch does),
    beside the floor, with the minor page faults per frame."""
    times: dict[str, list[float]] = {k: [] for k in variants}
    faults: dict[str, list[float]] = {k: [] for k in variants}
    names = list(variants)
    for r in range(rounds):
        for name in rotated(names, r):
            fn = variants[name]
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.process_time()
            outputs = fn()
            times[name].append((time.process_time() - t0) / len(outputs))
            faults[name].append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / len(outputs))
            del outputs
    fl = float(np.median(times[FLOOR]))
    print(f"{'variant':34s} {'ms/frame':>9s} {'x floor':>8s} {'page faults/frame':>18s}")
    for name, ts in times.items():
        ms = float(np.median(ts))
        print(f"{name:34s} {ms * 1e3:9.2f} {ms / fl:8.2f} {np.median(faults[name]):18.0f}")

if __name__ == "__main__":
    main()
