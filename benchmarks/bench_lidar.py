"""LiDAR projections beside a numpy floor of the same arithmetic, in one process.

* range image: a 128 × 2048 scan (262 144 points, float32, an Ouster OS1-128 at 2048 columns) → 128 × 2048;
  ours with uniform rows (field of view) beside that floor, and with rows from a ring field beside a floor of the
  ring arithmetic (rows from the ring, each row's mean elevation over every 16th column);
* camera: a 120 000-point KITTI-like sweep (float32) → 1242 × 375 through ``P_rect_02 · R_rect_00 ·
  Tr_velo_to_cam``.

The floor is the minimal numpy code of the same arithmetic with nothing else: no finite / zero-point filter, no
counts, no checks (range: hypot, atan2 twice, the two floors, the field-of-view mask, a min-reduction; camera: the
matrix product, the divisions, the floors, the image mask, a min-reduction). Rows run in rounds in a rotating order
(``_rounds.py``); a row's time is CPU time on one thread (so other tenants of a shared machine inflate it less than
wall time), its median over rounds of the best of ``--repeat`` calls, and a ratio (floor time ÷ ours, so > 1 is
faster than the floor) is the median of the rounds' own ratios, with their range.

    python benchmarks/bench_lidar.py [--rounds 9] [--repeat 5]
"""
from __future__ import annotations

import argparse
import math
import os
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # one thread: CPU time is then the time of the arithmetic itself

import numpy as np  # noqa: E402

from _rounds import per_round_ratio, rotated  # noqa: E402
from defm_data.convert.sources.lidar.camera import CameraProjection, project_to_camera
from defm_data.convert.sources.lidar.rangeimage import RangeGrid, range_image
from defm_data.format.sample import Intrinsics
from defm_data.malloc import keep_freed_memory

VELO = np.array([[7.533745e-03, -9.999714e-01, -6.166020e-04, -4.069766e-03],
                 [1.480249e-02, 7.280733e-04, -9.998902e-01, -7.631618e-02],
                 [9.998621e-01, 7.523790e-03, 1.480755e-02, -2.717806e-01], [0, 0, 0, 1.0]])
R_RECT = np.eye(4)
R_RECT[:3, :3] = [[9.999239e-01, 9.837760e-03, -7.445048e-03], [-9.869795e-03, 9.999421e-01, -4.278459e-03],
                  [7.402527e-03, 4.351614e-03, 9.999631e-01]]
P_RECT = np.array([[7.215377e+02, 0, 6.095593e+02, 4.485728e+01], [0, 7.215377e+02, 1.728540e+02, 2.163791e-01],
                   [0, 0, 1.0, 2.745884e-03]])


def ouster_scan(rows: int = 128, cols: int = 2048, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """One full revolution: every beam at every azimuth (beams equally spaced over ±22.4°), random ranges."""
    rng = np.random.default_rng(seed)
    up, down = 22.5, -22.5
    e = np.radians(np.linspace(up - 0.1, down + 0.1, rows))[:, None]
    a = np.radians(180.0 - (np.arange(cols) + 0.5) * 360.0 / cols)[None, :]
    r = rng.uniform(1.0, 80.0, (rows, cols))
    pts = np.stack([r * np.cos(e) * np.cos(a), r * np.cos(e) * np.sin(a), r * np.sin(e) * np.ones_like(a)], -1)
    ring = np.repeat(np.arange(rows), cols)
    return pts.reshape(-1, 3).astype(np.float32), ring


def kitti_sweep(n: int = 120_000, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    el = np.radians(rng.uniform(-24.8, 2.0, n))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    return (d * rng.uniform(2.0, 80.0, (n, 1))).astype(np.float32)


def _floor_polar(pts: np.ndarray, cols: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, column, elevation) of every point, the floors' shared arithmetic."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        flat = np.sqrt(x * x + y * y)
        rng = np.sqrt(flat * flat + z * z)
        az = 2.0 * np.arctan(np.where(x >= 0, y / (flat + x), (flat - x) / y))
        col = np.floor((math.pi - az) * (cols / (2 * math.pi))).astype(np.int64)
        elev = np.arctan(z / flat)
    col[col >= cols] = 0
    return rng, col, elev


def _closest(cells: np.ndarray, values: np.ndarray, rows: int, cols: int) -> np.ndarray:
    img = np.full(rows * cols, np.inf, np.float32)
    np.minimum.at(img, cells, values)
    img[img == np.inf] = 0
    return img.reshape(rows, cols)


def floor_range(pts: np.ndarray, rows: int, cols: int, up: float, down: float) -> np.ndarray:
    rng, col, elev = _floor_polar(pts, cols)
    t = (math.radians(up) - elev) * (rows / math.radians(up - down))
    ok = (t >= 0) & (t < rows)
    return _closest(t[ok].astype(np.int64) * cols + col[ok], rng[ok], rows, cols)


def floor_ring(pts: np.ndarray, ring: np.ndarray, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows from the ring (Velodyne order: ring 0 at the bottom) and each row's mean elevation in micro-degrees
    over every 16th column, as ours records it."""
    rng, col, elev = _floor_polar(pts, cols)
    ok = (ring >= 0) & (ring < rows)
    r, c = ring[ok], col[ok]
    some = (c & 15) == 0
    micro = np.rint(np.multiply(elev[ok][some], 180e6 / math.pi, dtype=np.float64))
    mean = np.bincount(r[some], weights=micro, minlength=rows) / np.bincount(r[some], minlength=rows)
    return _closest((rows - 1 - r) * cols + c, rng[ok], rows, cols), mean


def atan2_floor_range(pts: np.ndarray, rows: int, cols: int, up: float, down: float) -> np.ndarray:
    """The same image with numpy's hypot and arctan2 (RangeNet++'s arithmetic), for comparison."""
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    flat = np.hypot(x, y)
    rng = np.hypot(flat, z)
    col = np.floor((math.pi - np.arctan2(y, x)) * (cols / (2 * math.pi))).astype(np.int64)
    col[col >= cols] = 0
    t = (math.radians(up) - np.arctan2(z, flat)) * (rows / math.radians(up - down))
    ok = (t >= 0) & (t < rows)
    return _closest(t[ok].astype(np.int64) * cols + col[ok], rng[ok], rows, cols)


def floor_camera(pts: np.ndarray, m: np.ndarray, w: int, h: int) -> np.ndarray:
    q = pts.astype(np.float64) @ m[:, :3].T + m[:, 3]
    front = q[:, 2] > 0
    q = q[front]
    u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    c, r = np.floor(u + 0.5).astype(np.int64), np.floor(v + 0.5).astype(np.int64)
    ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
    img = np.full(w * h, np.inf)
    np.minimum.at(img, r[ok] * w + c[ok], q[ok, 2])
    img[img == np.inf] = 0
    return img.reshape(h, w)


def best_ms(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return min(times) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    keep_freed_memory()  # as every defm-data command runs: fresh image buffers do not fault in page by page
    scan, ring = ouster_scan()
    grid = RangeGrid(128, 2048, 22.5, -22.5)
    sweep = kitti_sweep()
    m = P_RECT @ R_RECT @ VELO
    cam = CameraProjection(1242, 375, m, Intrinsics(P_RECT[0, 0], P_RECT[1, 1], P_RECT[0, 2], P_RECT[1, 2]))
    # the two sides compute the same images
    assert np.array_equal(range_image(scan, grid)[0], floor_range(scan, 128, 2048, 22.5, -22.5))
    # ouster_scan numbers its rings top-down: the ring floor (bottom-up) then sees the image upside down
    assert np.array_equal(range_image(scan, grid, 127 - ring)[0], floor_ring(scan, 127 - ring, 128, 2048)[0])
    # the arctan2 arithmetic puts the same points in the same cells (its ranges differ in the last bit)
    ref = atan2_floor_range(scan, 128, 2048, 22.5, -22.5)
    assert np.array_equal(ref > 0, range_image(scan, grid)[0] > 0)
    assert np.array_equal(project_to_camera(sweep, cam)[0], floor_camera(sweep, m, 1242, 375))
    rows = {
        "range floor": lambda: floor_range(scan, 128, 2048, 22.5, -22.5),
        "range, hypot + arctan2": lambda: atan2_floor_range(scan, 128, 2048, 22.5, -22.5),
        "range ours (field of view)": lambda: range_image(scan, grid),
        "ring floor": lambda: floor_ring(scan, ring, 128, 2048),
        "range ours (ring rows)": lambda: range_image(scan, grid, ring),
        "camera floor": lambda: floor_camera(sweep, m, 1242, 375),
        "camera ours": lambda: project_to_camera(sweep, cam),
    }
    times: dict[str, list[float]] = {k: [] for k in rows}
    for r in range(args.rounds):
        for name in rotated(list(rows), r):
            times[name].append(best_ms(rows[name], args.repeat))
    print(f"{'row':30s} {'CPU ms':>12s} {'x floor (range)':>22s}")
    for name in rows:
        floor = ("ring floor" if "ring" in name else "range floor") if name.startswith(("range", "ring")) \
            else "camera floor"
        med = float(np.median(times[name]))
        if name in ("range floor", "ring floor", "camera floor"):
            print(f"{name:30s} {med:12.2f} {'1.00':>22s}")
        else:
            ratio, lo, hi = per_round_ratio(times[floor], times[name])
            print(f"{name:30s} {med:12.2f} {ratio:10.2f} ({lo:.2f}-{hi:.2f})")
    print(f"(points: range {len(scan):,} -> 128 x 2048; camera {len(sweep):,} -> 1242 x 375, "
          f"{int((project_to_camera(sweep, cam)[0] > 0).sum()):,} pixels filled)")


if __name__ == "__main__":
    main()
