"""Input enumeration: the shared policy walk (links, metadata, odd names) against ``pathlib.Path.glob``.

Builds a KITTI-like tree (drives × cameras × maps of PNG frames, plus an RGB folder per drive the pattern must not
enter) and times, in one run, ``Converter.rel_items``'s :class:`~defm_data.convert.inputs.InputTree` and the
``sorted(str(p.relative_to(root)) for p in root.glob(pattern) if p.is_file())`` it replaced, on the same pattern.
Both give the same list here (no links, no odd names); the walk also counts what the policy skips.

    python benchmarks/bench_enumeration.py [--drives 40 --frames 250] [--repeat 5]
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from defm_data.convert.inputs import InputTree

PATTERN = "**/proj_depth/groundtruth/image_0[23]/*.png"


def build(root: Path, drives: int, frames: int) -> int:
    n = 0
    for d in range(drives):
        drive = root / "train" / f"2011_09_26_drive_{d:04d}_sync"
        for cam in ("image_02", "image_03"):
            for kind in ("groundtruth", "velodyne_raw"):
                folder = drive / "proj_depth" / kind / cam
                folder.mkdir(parents=True)
                for i in range(frames):
                    (folder / f"{i + 5:010d}.png").touch()
                    n += 1
            rgb = drive / cam / "data"  # the raw RGB frames beside the depth: not matched, not entered
            rgb.mkdir(parents=True)
            for i in range(frames):
                (rgb / f"{i:010d}.jpg").touch()
                n += 1
    return n


def timed(fn, repeat: int) -> tuple[float, list[str]]:
    times, out = [], []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--drives", type=int, default=40)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        total = build(root, a.drives, a.frames)
        ours_s, ours = timed(lambda: InputTree(root).glob(PATTERN), a.repeat)
        glob_s, floor = timed(lambda: sorted(str(p.relative_to(root)) for p in root.glob(PATTERN) if p.is_file()),
                              a.repeat)
        assert ours == floor, "the policy walk and pathlib disagree on a plain tree"
        print(f"tree: {total} files, {len(ours)} matching `{PATTERN}` (median of {a.repeat})")
        print(f"{'enumeration':32s} {'s':>8s} {'files/s':>12s} {'vs pathlib':>10s}")
        for name, secs in (("InputTree.glob (policy walk)", ours_s), ("pathlib.Path.glob + is_file", glob_s)):
            print(f"{name:32s} {secs:8.3f} {len(ours) / secs:12,.0f} {glob_s / secs:9.2f}x")


if __name__ == "__main__":
    main()
