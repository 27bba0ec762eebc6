"""Decompression and header bombs: peak memory of a conversion with and without them, in one run.

Three folders of the same three real Redwood frames (``../shared/realdata/open3d_rgbd/depth``): clean; plus an
778 KB PNG of 20000×20000 16-bit pixels (800 MB decoded) and a 200-byte ``.npy`` whose header declares
100000×100000 float32 (37 GiB); and the same with ``--max-pixels`` raised past the PNG, which is what converting
without the check did. Each conversion runs in its own process; the figures are its peak RSS and wall time.

    python benchmarks/bench_bombs.py
"""
from __future__ import annotations

import json
import shutil
import struct
import subprocess
import sys
import tempfile
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "realdata" / "open3d_rgbd" / "depth"

PROBE = """
import json, resource, sys, time
from defm_data.convert.engine import ConvertSpec, convert
t0 = time.perf_counter()
s = convert(ConvertSpec(source="folder", root=sys.argv[1], out=sys.argv[2], options={"scale": 0.001},
                        max_pixels=int(sys.argv[3]) or None), progress=False)
print(json.dumps({"samples": s.num_samples, "skipped": {k: v["count"] for k, v in s.skipped.items()},
                  "seconds": time.perf_counter() - t0,
                  "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bomb(path: Path, side: int = 20000) -> None:
    z = zlib.compressobj(9)
    rows = b"\0" * ((1 + 2 * side) * 100)
    idat = b"".join([z.compress(rows) for _ in range(side // 100)] + [z.flush()])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 16, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def npy_bomb(path: Path) -> None:
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }"
    header = header + " " * (117 - len(header)) + "\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + b"\0" * 72)


def probe(root: Path, out: Path, max_pixels: int = 0) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE, str(root), str(out), str(max_pixels)], capture_output=True,
                       text=True)
    if r.returncode:
        return {"failed": r.stderr.strip().splitlines()[-1][:120]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    if not REAL.is_dir():
        sys.exit(f"needs the real frames at {REAL}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        clean, bombs = tmp / "clean", tmp / "bombs"
        for d in (clean, bombs):
            d.mkdir()
            for p in sorted(REAL.glob("*.png")):
                shutil.copy(p, d / p.name)
        png_bomb(bombs / "bomb.png")
        npy_bomb(bombs / "bomb.npy")
        sizes = {p.name: p.stat().st_size for p in bombs.glob("bomb.*")}
        rows = [("clean: 3 real 640x480 frames", probe(clean, tmp / "o1")),
                ("+ PNG and .npy bombs (default limit)", probe(bombs, tmp / "o2")),
                ("+ bombs, --max-pixels 10^9 (no check)", probe(bombs, tmp / "o3", 10**9))]
        print(f"bombs: bomb.png {sizes['bomb.png'] / 1e3:.0f} KB (20000x20000 uint16), "
              f"bomb.npy {sizes['bomb.npy']} B (100000x100000 float32)")
        print(f"{'run':40s} {'samples':>7s} {'peak RSS MB':>11s} {'s':>6s}  skipped")
        for name, r in rows:
            if "failed" in r:
                print(f"{name:40s} failed: {r['failed']}")
                continue
            print(f"{name:40s} {r['samples']:7d} {r['maxrss_mb']:11.0f} {r['seconds']:6.2f}  {r['skipped']}")


if __name__ == "__main__":
    main()
